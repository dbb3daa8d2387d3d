# expect-key: period_us
# expect: must be > 0
mass: 0.1
force_bound: 1.0
period_us: 0
