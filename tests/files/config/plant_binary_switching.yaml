# expect-key: perturbation.binary.switching
# expect: poisson, periodic
mass: 0.1
force_bound: 1.0
perturbation:
  binary: {switching: random}
