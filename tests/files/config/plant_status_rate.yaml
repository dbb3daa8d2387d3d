# expect-key: status_rate_hz
# expect: exceeds the tick rate
mass: 0.1
force_bound: 1.0
period_us: 1000
status_rate_hz: 5000
