# expect-key: perturbation.friction
# expect: expected a mapping
mass: 0.1
force_bound: 1.0
perturbation:
  friction: 0.5
