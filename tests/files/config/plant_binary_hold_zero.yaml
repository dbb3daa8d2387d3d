# expect-key: perturbation.binary.hold_s
# expect: must be > 0
mass: 0.1
force_bound: 1.0
perturbation:
  binary: {hold_s: 0}
