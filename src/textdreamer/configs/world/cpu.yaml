# SYN cpu (the default of `make run`): ~24 houses of 15-40 viewpoints, ~1.4k train instructions.
train_houses: 16
val_unseen_houses: 4
test_houses: 4
two_floor_prob: 0.5
rooms_per_floor_min: 5
rooms_per_floor_max: 9
max_room_cells: 4
train_paths_per_house: 30
val_seen_paths_per_house: 4
val_unseen_paths_per_house: 25
test_paths_per_house: 25
