# expect-key: law.q
# expect: must be odd
mass: 0.1
force_bound: 1.0
law: {kind: ntsm, p: 3, q: 2}
