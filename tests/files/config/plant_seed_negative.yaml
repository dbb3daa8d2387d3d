# expect-key: seed
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
seed: -1
