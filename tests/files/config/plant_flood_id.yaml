# expect-key: faults.flood_id
# expect: 0..2047
mass: 0.1
force_bound: 1.0
faults: {flood_id: 0x800}
