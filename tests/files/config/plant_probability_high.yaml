# expect-key: faults.drop_fraction
# expect: [0, 1]
mass: 0.1
force_bound: 1.0
faults: {drop_fraction: 1.5}
