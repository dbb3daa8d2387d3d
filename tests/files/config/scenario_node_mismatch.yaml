# expect-key: plant.axis.node_id
# expect: differs from controller.axis.node_id
name: x
controller: {axis: {node_id: 1}}
plant: {axis: {node_id: 2}}
