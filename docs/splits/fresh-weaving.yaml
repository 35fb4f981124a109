# povl prepare --splits for the fresh extended benchmark (povl simulate --extended --out povl_data/benchmark-fresh-extended --seed-offset 7000):
# its five weaving recordings are the test split (held out: no planner rule was tuned there); val: its 4, 9, 14 (the default val's sites and demand)
train: [1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 15, 21, 22, 23, 24, 25]
val: [4, 9, 14]
test: [16, 17, 18, 19, 20]
