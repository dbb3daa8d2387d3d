# expect-key: watchdog.status_rate_hz
# expect: exceeds the loop rate
mass: 0.1
force_bound: 1.0
period_us: 1000
watchdog: {status_rate_hz: 2000}
