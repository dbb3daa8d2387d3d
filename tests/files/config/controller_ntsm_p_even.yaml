# expect-key: law.p
# expect: must be odd
mass: 0.1
force_bound: 1.0
law: {kind: ntsm, p: 4, q: 3}
