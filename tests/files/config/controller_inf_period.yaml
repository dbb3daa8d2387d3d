# expect-key: period_us
# expect: must be finite
mass: 0.1
force_bound: 1.0
period_us: .inf
