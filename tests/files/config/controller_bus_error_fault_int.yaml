# expect-key: watchdog.bus_error_fault
# expect: expected true or false
mass: 0.1
force_bound: 1.0
watchdog: {bus_error_fault: 1}
