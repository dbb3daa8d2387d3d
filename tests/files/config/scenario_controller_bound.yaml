# expect-key: plant.perturbation
# expect: controller.force_bound
name: x
controller: {force_bound: 0.4}
plant:
  force_bound: 1.0
  perturbation: {friction: {coulomb: 0.5}}
