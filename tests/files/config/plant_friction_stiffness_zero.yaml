# expect-key: perturbation.friction.stiffness
# expect: must be > 0
mass: 0.1
force_bound: 1.0
perturbation:
  friction: {stiffness: 0}
