# expect-key: realtime.priority
# expect: 1..99
mass: 0.1
force_bound: 1.0
realtime: {priority: 100}
