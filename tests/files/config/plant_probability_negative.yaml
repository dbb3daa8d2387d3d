# expect-key: faults.corrupt_crc_fraction
# expect: [0, 1]
mass: 0.1
force_bound: 1.0
faults: {corrupt_crc_fraction: -0.1}
