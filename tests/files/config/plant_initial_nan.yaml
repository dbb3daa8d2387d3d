# expect-key: initial.position
# expect: must be finite
mass: 0.1
force_bound: 1.0
initial: {position: .nan}
