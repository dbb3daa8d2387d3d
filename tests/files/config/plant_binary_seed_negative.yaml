# expect-key: perturbation.binary.seed
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
perturbation:
  binary: {seed: -3}
