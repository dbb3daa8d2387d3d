# expect-key: command_timeout_periods
# expect: must be >= 1
mass: 0.1
force_bound: 1.0
command_timeout_periods: 0
