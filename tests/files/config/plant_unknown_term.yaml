# expect-key: perturbation.frction
# expect: did you mean 'friction'
mass: 0.1
force_bound: 1.0
perturbation:
  frction: {}
