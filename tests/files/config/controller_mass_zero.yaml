# expect-key: mass
# expect: must be > 0
mass: 0
force_bound: 1.0
