# povl prepare --splits for the fresh test-only recordings 81-95 (povl simulate --out povl_data/benchmark-fresh --id-offset 80 --seed-offset 7000)
# beside the default benchmark: val is its val split; its own test recordings are listed as train (nothing trains on them here)
train: [1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 15]
val: [4, 9, 14]
test: [81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95]
