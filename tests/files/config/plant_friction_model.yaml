# expect-key: perturbation.friction.model
# expect: must be one of dahl
mass: 0.1
force_bound: 1.0
perturbation:
  friction: {model: lugre}
