# expect-key: perturbation.constant.value
# expect: required key is missing
mass: 0.1
force_bound: 1.0
perturbation:
  constant: {}
