# expect-key: faults.silent_for_s
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
faults: {silent_at_s: 0.5, silent_for_s: -1}
