# expect-key: axis.node_id
# expect: 0..63
mass: 0.1
force_bound: 1.0
axis: {node_id: -1}
