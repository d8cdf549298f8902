# SYN tiny: a handful of small houses and a few dozen episodes, generated in seconds (tests, CI).
train_houses: 3
val_unseen_houses: 1
test_houses: 1
two_floor_prob: 0.5
rooms_per_floor_min: 4
rooms_per_floor_max: 6
max_room_cells: 4
train_paths_per_house: 6
val_seen_paths_per_house: 2
val_unseen_paths_per_house: 6
test_paths_per_house: 6
