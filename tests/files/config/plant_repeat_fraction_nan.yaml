# expect-key: faults.repeat_counter_fraction
# expect: must be finite
mass: 0.1
force_bound: 1.0
faults: {repeat_counter_fraction: .nan}
