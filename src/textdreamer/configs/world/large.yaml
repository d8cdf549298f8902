# SYN large: R2R-sized (90 houses: 61 train, 11 val_unseen, 18 test; R2R-like episode counts),
# houses of MP3D size (real scans: mean 117 viewpoints, degree 4.1, edge 2.3 m).
train_houses: 61
val_unseen_houses: 11
test_houses: 18
two_floor_prob: 0.85
rooms_per_floor_min: 16
rooms_per_floor_max: 28
max_room_cells: 6
cell_m: 1.9
diagonal_edge_prob: 1.0
skip_edge_prob: 0.8
door_fan_prob: 0.6
train_paths_per_house: 77
val_seen_paths_per_house: 6
val_unseen_paths_per_house: 71
test_paths_per_house: 77
