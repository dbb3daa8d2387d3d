# expect-key: faults.delay_periods
# expect: expected an integer
mass: 0.1
force_bound: 1.0
faults: {delay_periods: 1.5}
