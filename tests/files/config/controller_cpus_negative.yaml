# expect-key: realtime.cpus
# expect: must be >= 0
mass: 0.1
force_bound: 1.0
realtime: {cpus: [-1]}
