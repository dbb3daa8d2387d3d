# expect-key: realtime.cpus
# expect: duplicate CPU
mass: 0.1
force_bound: 1.0
realtime: {cpus: [1, 1]}
