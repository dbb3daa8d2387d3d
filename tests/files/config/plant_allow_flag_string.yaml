# expect-key: allow_unbounded_perturbation
# expect: expected true or false
mass: 0.1
force_bound: 1.0
allow_unbounded_perturbation: "yes"
