# povl prepare --splits for held-out on-ramp sites: the wide benchmark's generator with another seed
# (povl simulate --wide 12 --seed 2 --out povl_data/benchmark-wide-heldout: twelve sites drawn anew,
# ids 21-32, none of them trained on) beside the default benchmark, whose train and val splits stay
train: [1, 2, 3, 6, 7, 8, 11, 12, 13]
val: [4, 9, 14]
test: [21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32]
