# povl prepare --splits for held-out on-ramp sites: the wide benchmark's generator with another seed
# (povl simulate --wide 12 --seed 2 --out povl_data/benchmark-wide-heldout: twelve sites drawn anew,
# ids 21-32, none of them trained on) beside the default benchmark: val is its val split; its own test
# recordings are listed as train (nothing trains on them here)
train: [1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 15]
val: [4, 9, 14]
test: [21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32]
