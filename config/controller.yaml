# otsm-controller configuration.
#
# One file per axis: otsm-install-units puts it at /etc/otsm/axis0.yaml, which the unit
# otsm-controller@axis0 reads (/etc/otsm/%i.yaml). Any key can be overridden on the command line:
#   otsm-controller --config /etc/otsm/axis0.yaml --set law.alpha=0.7 --set bus.channel=can1
# Units: positions in "units" (whatever the encoder reports, e.g. m or rad), forces in force units
# (N or N*m), mass in force*s^2/unit (kg or kg*m^2). Use one consistent system throughout.
#
# Every key is checked: an unknown key, a wrong type, a non-finite number or a value outside its
# range stops the controller at start-up with this file's name and the dotted key.
#
# Control law (OTSM):  s = x1 + alpha*m/U * x2*|x2|,   u = -U*sign(s)
#   x1 = position - setpoint.position, x2 = velocity - setpoint.velocity.
# It rejects any matched perturbation |xi| < U (friction, disturbances); choose force_bound above
# the largest disturbance the axis can meet.

axis:
  # CAN node number 0..63. Frame ids are node_id << 5 | message type, so the controller and
  # the drive/emulator of one axis must use the same node_id.
  node_id: 0

# Model mass m (kg, or kg*m^2 for a rotary axis). REQUIRED: there is no safe default for a real
# axis. Too small a value makes the switching curve too steep (overshoot, twisting); too large
# brakes too early (slower convergence).
mass: 0.1

# Control bound U (N, or N*m): the controller commands u = +-force_bound. REQUIRED. Must be within
# what the drive can deliver, and larger than any disturbance |xi| it has to reject.
force_bound: 1.0

law:
  # otsm      optimal terminal sliding mode (the default; uses alpha)
  # tsm       terminal sliding mode  s = x2 + beta*sqrt(|x1|)*sign(x1)   (uses beta)
  # ntsm      non-singular TSM       s = x1 + |x2|^(p/q)*sign(x2)/beta   (uses beta, p, q)
  # bang_bang time-optimal switching curve x1 + m/(2U)*x2*|x2| = 0      (no gains)
  # (see otsm_rt/laws.py for the exact definitions)
  kind: otsm
  # OTSM shaping factor alpha > 0 (dimensionless), without perturbation:
  #   > 0.5 terminal sliding mode (reaches the curve, then slides into the origin)
  #   = 0.5 time-optimal (Fuller) switching curve: settles in 2*sqrt(m*|x1|/U)
  #   < 0.5 twisting around the origin; -> 0 harmonic oscillation
  # A perturbation xi slides only while xi*sign(x2) < U*(1 - 1/(2*alpha)): friction (which
  # brakes) lowers the bound, a push along the motion raises it (|xi| = U/2: alpha > 1).
  # otsm-tune measures it from a recorded run and recommends alpha (README, "Tuning alpha").
  alpha: 0.6
  # TSM/NTSM gain beta > 0.
  beta: 1.0
  # NTSM exponent p/q: p and q positive odd integers with 1 < p/q < 2.
  p: 5
  q: 3

setpoint:
  # Target position (units) and velocity (units/s) at start-up. A SETPOINT frame on the bus
  # replaces them at run time.
  position: 0.0
  velocity: 0.0

limits:
  # Safety envelope. Leaving it (position below position_min or above position_max, |velocity|
  # above velocity_max) raises the LIMIT fault: the controller enters FAULT (safe state) until
  # a CLEAR_FAULT command. null = no limit. The start-up setpoint must lie inside.
  position_min: null    # units
  position_max: null    # units
  velocity_max: null    # units/s, > 0

# Control period in microseconds (> 0). The controller is event-driven (it answers each ENCODER
# frame); the period is the expected feedback interval, used by the watchdog below.
period_us: 1000

watchdog:
  # FEEDBACK_TIMEOUT fault when no valid ENCODER frame arrived for this many periods (>= 1).
  feedback_timeout_periods: 3.0
  # REJECT_RATE fault once reject_max of the last reject_window received frames were rejected
  # (bad CRC, repeated/skipped alive counter, wrong DLC, non-finite value...).
  # Integers, 1 <= reject_max <= reject_window.
  reject_window: 100
  reject_max: 10
  # CONTROLLER_STATUS frame rate in Hz (> 0, at most the loop rate 1e6/period_us).
  status_rate_hz: 20.0
  # true: a CAN bus error (error frame, error-passive, bus-off) is a fault -> safe state.
  bus_error_fault: true

bus:
  # python-can interface and channel. Precedence: command line > environment variables
  # CAN_INTERFACE / CAN_CHANNEL > these keys. null = not set here.
  interface: socketcan  # socketcan on Linux; "virtual" for in-process tests
  channel: vcan0        # e.g. can0 on a target, vcan0 on a bench
  # Bit rate in bit/s, or null. SocketCAN ignores it: set it with
  #   ip link set can0 type can bitrate 1000000
  bitrate: null
  # Extra keyword arguments passed as-is to can.Bus(), e.g. {receive_own_messages: false}.
  options: {}

realtime:
  # Real-time process setup. Without the privileges (CAP_SYS_NICE, CAP_IPC_LOCK, or the systemd
  # unit's LimitRTPRIO/LimitMEMLOCK) each step only logs a warning and the controller runs anyway.
  enabled: true
  # SCHED_FIFO priority 1..99. Keep it below the CAN interrupt threads (ksoftirqd, irq/*-can).
  priority: 80
  # CPU affinity: a list of CPU numbers, e.g. [1] (ideally an isolated CPU), or null for none.
  cpus: null
  # Lock all current and future memory (mlockall) so page faults cannot stall the loop.
  mlockall: true
  # Python garbage collector in the loop: freeze (gc.freeze() after start-up, then collect only
  # new objects), disable (no collection at all while running) or 'off' (leave it alone).
  # Quote 'off': bare off is a boolean in YAML 1.1.
  gc: freeze
  # Timer slack in nanoseconds (prctl PR_SET_TIMERSLACK) for precise wake-ups, >= 1; null leaves
  # the default (50 us).
  timer_slack_ns: 1
