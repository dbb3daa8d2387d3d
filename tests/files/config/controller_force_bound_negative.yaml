# expect-key: force_bound
# expect: must be > 0
mass: 0.1
force_bound: -1
