# expect-key: initial.positon
# expect: did you mean 'position'
mass: 0.1
force_bound: 1.0
initial: {positon: -1}
