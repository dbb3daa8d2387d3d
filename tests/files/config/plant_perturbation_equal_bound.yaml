# expect-key: perturbation
# expect: is not < force_bound
mass: 0.1
force_bound: 1.0
perturbation:
  constant: {value: -1.0}
