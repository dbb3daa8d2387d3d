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
  # How the controller judges its feedback and its links, and what it does when it gives up.
  # Every frame is judged by its kernel receive timestamp (its arrival), not by when the loop
  # took it out of the socket. Budgets at the default 1 kHz:
  #
  #   fault              detected when                                 within        latched
  #   FEEDBACK_TIMEOUT   no valid Encoder frame arrived for             10 ms         yes
  #                      feedback_timeout_periods, or lost_max of the
  #                      last reject_window frames missing (E2E NODATA)
  #   FEEDBACK_STALE     stale_max newest frames in a row older than    3 frames      yes
  #                      max_feedback_age_periods, or the drive refused
  #                      our commands as stale stale_max frames in a row
  #   REJECT_RATE        reject_max of the last reject_window frames    20 frames     yes
  #                      of a stream bad (E2E INVALID): Encoder, or
  #                      Setpoint/Control (the host stream)
  #   BUS_ERROR          CAN controller error-passive (bus_error_fault) 1 error frame yes
  #   BUS_OFF            bus-off, or sends/receives failing             1 frame       yes
  #   LIMIT              a valid frame outside limits:                  1 frame       yes
  #   INTERNAL           an exception in a handler, a NaN from the law  at once       yes
  #
  # Every fault latches: FAULT holds the safe state until a CLEAR_FAULT, refused while its
  # cause persists (limit, bus-off, a link still INVALID/NODATA). Not faults -- counted, logged
  # at most once a second, published in ControllerHealth and the stats line, and gone by
  # themselves: a single stale frame (not answered), superseded frames (a newer one was
  # queued), loop overruns, CAN error-warning, protocol/stuff/form/ACK errors, lost arbitration,
  # and a link that is VALID again (the E2E state recovers on its own, with hysteresis at half
  # the thresholds). Whatever the controller does, the drive's own command timeout
  # (plant.yaml: command_timeout_periods, 3 ms) takes the force to zero on a dead link.
  #
  # FEEDBACK_TIMEOUT when no valid ENCODER frame arrived for this many periods (>= 1). 10: with
  # 10 % of the frames lost at random a gap of 9 lost frames in a row comes once in ~13 days
  # at 1 kHz (3 periods -- two lost frames plus jitter -- tripped about every 0.1 s).
  feedback_timeout_periods: 10.0
  # Oldest feedback (periods since its arrival, > 0) a command may be computed from. The answer
  # to sample k must reach the drive before its tick k+1 to act without an extra sample of
  # delay; the drive refuses answers older than its stale_command_periods (3) on arrival. 2
  # leaves one period for the bus and the drive: the loop's own budget is 2 ms, 8x the target's
  # worst reaction latency (<= 250 us). An older newest frame is counted "stale", not answered
  # (the drive holds the previous command, its timeout bounds that), and stale_max of them in
  # a row are FEEDBACK_STALE with the safe command at once.
  max_feedback_age_periods: 2.0
  # Stale frames in a row (integer >= 1) that fault FEEDBACK_STALE; also the number of Encoder
  # frames in a row, while ACTIVE, whose drive status says it refused our commands as stale.
  stale_max: 3
  # E2E link supervision (AUTOSAR E2E profile-2 state machine, otsm_rt/supervision.py) over
  # the last reject_window frames of each stream (the Encoder stream; the Setpoint/Control
  # stream). Bad data (CRC, repeated counter, DLC, out of range, non-finite) counts as an
  # error; missing data (a counter gap, a counter jump beyond max_delta) as missing, separately.
  #   errors  >= reject_max -> INVALID -> REJECT_RATE   (20 of 100: at 5 % random CRC errors
  #                                         the window reaches 20 once in ~15 h at 1 kHz)
  #   missing >= lost_max   -> NODATA  -> FEEDBACK_TIMEOUT (35 of 100: at 10 % random drops
  #                                         practically never; a link losing half its frames
  #                                         trips within ~70 frames). 0 or > reject_window: off.
  # A node babbling bad frames of our ids takes the axis safe after reject_max of them (20 ms
  # at 1 kHz, less at a higher rate); a dead link after feedback_timeout_periods.
  # Integers, 1 <= reject_max <= reject_window, lost_max >= 0.
  reject_window: 100
  reject_max: 20
  lost_max: 35
  # CONTROLLER_STATUS (+ CONTROLLER_REJECTS, CONTROLLER_HEALTH) frame rate in Hz (> 0, at most
  # the loop rate 1e6/period_us).
  status_rate_hz: 20.0
  # true: the CAN controller going error-passive (its error counter past 127: it can still
  # send, but the bus is in bad shape) is the BUS_ERROR fault. false: counted and logged only.
  # Bus-off is always the BUS_OFF fault. Error-warning and protocol errors are only counted,
  # by reason (stats line bus_errors=...): CAN recovers from them by itself.
  bus_error_fault: true
  # What "safe" means while the feedback is still valid -- DISABLE, LIMIT, BUS_ERROR, a
  # REJECT_RATE of the host stream (like moteus' timeout modes):
  #   zero   u = 0 at once (the axis coasts; friction stops it)
  #   brake  u = -force_bound*sign(velocity) until standstill (|v| <= force_bound/mass *
  #          period: one more period of full force would reverse it), then u = 0
  # Feedback loss or doubt (FEEDBACK_TIMEOUT, FEEDBACK_STALE, REJECT_RATE of the Encoder
  # stream, BUS_OFF, INTERNAL) is always u = 0: braking needs a velocity to trust.
  safe_state: zero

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
  # PM QoS: hold /dev/cpu_dma_latency at this many microseconds (>= 0) while running, so the CPU
  # never sleeps in an idle state slower to leave (0: it polls instead of halting, as cyclictest
  # does). Measured on a 2-vCPU VM host (issue 14): with 0 held the answer takes p50 25 us at
  # 2.7-3.3 % CPU instead of 73 us at 6.4-8.0 %, because an idle CPU wakes with cold caches. The cost is
  # power. null leaves it alone. Needs root: the shipped units (a DynamicUser) set it to null
  # and otsm-cpu-latency.service holds it for them. A kernel without cpuidle has nothing to hold
  # (reported as no-cpuidle, no warning).
  cpu_dma_latency_us: 0
