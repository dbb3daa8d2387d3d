# otsm-plant (plant emulator) configuration: an emulated axis  m*x'' = u + xi  on the CAN bus.
#
# Install as /etc/otsm/plant.yaml and edit. Any key can be overridden on the command line:
#   otsm-plant --config /etc/otsm/plant.yaml --set perturbation.harmonic.amplitude=0.3
#   otsm-plant --config /etc/otsm/plant.yaml --set perturbation.friction=null   # remove a term
# Units as in controller.yaml: positions in units, forces in force units, time in seconds.
#
# Every key is checked: an unknown key, a wrong type, a non-finite number or a value outside its
# range stops the emulator at start-up with this file's name and the dotted key.
#
# Each tick (period_us) the emulator applies the last FORCE_COMMAND (clipped to +-force_bound),
# adds the perturbation xi, integrates one step and sends an ENCODER frame.

axis:
  # CAN node number 0..63; must equal the controller's axis.node_id.
  node_id: 0

# Plant (true) mass m (kg, or kg*m^2). REQUIRED. It may differ from the controller's model mass
# to study a model mismatch.
mass: 0.1

# Actuator saturation U (force units): the applied force is clipped to +-force_bound. REQUIRED.
force_bound: 1.0

initial:
  # State at start: position (units) and velocity (units/s). The reference example starts at
  # (-1, 0): a unit step to the origin.
  position: -1.0
  velocity: 0.0

# Integration of the force over one tick:
#   zoh    exact for a force held constant over the tick (zero-order hold, as a real drive does)
#   euler  forward Euler, as in the paper's simulations (first order in the period)
integrator: zoh

# Perturbation xi(t): the sum of the terms listed below (leave a term out, or set it to null, to
# disable it; {} enables it with its defaults). The sum of the term bounds (friction: coulomb,
# harmonic/binary: |amplitude|, constant: |value|) must be < force_bound: the control law only
# rejects |xi| < U.
perturbation:
  # Coulomb friction with continuous presliding (Dahl model): the friction force F follows
  #   dF/dx = stiffness * (1 - F/coulomb * sign(v)),   xi = -F,
  # so it is continuous through zero velocity and saturates at coulomb*sign(v) while sliding.
  friction:
    model: dahl        # the only model so far
    coulomb: 0.5       # Coulomb force Fc (force units, > 0); also the bound of |xi|
    # Presliding stiffness sigma at F = 0 (force units per unit of position, > 0). The presliding
    # displacement is of the order coulomb/stiffness = 5e-5 units: negligible against a motion of
    # one unit, yet comparable to the ~1e-5 limit cycle of 1 kHz switching around the origin.
    stiffness: 1.0e4
  # Harmonic disturbance xi = amplitude * sin(omega*t + phase):
  # harmonic:
  #   amplitude: 0.5   # force units (bound |amplitude|); default 0.5
  #   omega: 20.0      # rad/s, >= 0; default 20
  #   phase: 0.0       # rad; default 0
  # Random binary disturbance xi in {-amplitude, +amplitude}:
  # binary:
  #   amplitude: 0.5        # force units (bound |amplitude|); default 0.5
  #   switching: poisson    # poisson: sign flips at random, mean hold hold_s;
  #                         # periodic: the sign is redrawn every hold_s
  #   hold_s: 0.1           # seconds, > 0
  #   seed: null            # integer >= 0 for this term's own stream; null: derived from seed below
  # Constant force xi = value (a load; gravity on an inclined axis):
  # constant:
  #   value: 0.2            # force units, REQUIRED when the term is present (bound |value|)

# true: accept a perturbation bound >= force_bound (the law can then not reject it; for
# demonstrating the failure only).
allow_unbounded_perturbation: false

encoder:
  # Position quantisation: counts per unit (e.g. 4096/(2*pi) for a 4096-count rotary encoder),
  # > 0, or null for no quantisation.
  counts_per_unit: null
  # Velocity reported in the ENCODER frame:
  #   true        the plant's true velocity
  #   difference  (position - previous position) / period, from the quantised position
  #   filtered    difference velocity through a first-order low-pass with time constant filter_tau_s
  velocity: "true"
  filter_tau_s: 0.002   # seconds, > 0 (used by velocity: filtered)
  position_noise: 0.0   # standard deviation of white noise added to the position (units, >= 0)
  velocity_noise: 0.0   # standard deviation of white noise added to the velocity (units/s, >= 0)

# Emulator tick in microseconds (> 0): an absolute-deadline loop, one ENCODER frame per tick.
period_us: 1000

# Seed (integer >= 0) of every random stream (binary perturbation, noise, fault injection), for
# reproducible runs; null: fresh entropy on each start.
seed: 0

# COMMAND_TIMEOUT (the emulator applies zero force) when no valid FORCE_COMMAND arrived for this
# many ticks (>= 1). Like ODrive's watchdog, the drive then stays disarmed (u = 0, the
# COMMAND_TIMEOUT bit set) until it has seen arm_commands fresh, in-sequence commands in a row.
command_timeout_periods: 3.0

# Commands in a row (integer >= 1) that re-arm the drive after a timeout (the first command
# after start arms it at once): each
# valid, fresh (see below), with the alive counter of the one before + 1. So after a stall
# of the controller the drive waits for a steady stream again instead of acting on the first
# frame that gets through. 3 costs 3 periods of zero force after each timeout.
arm_commands: 3

# A FORCE_COMMAND whose Answers counter names an Encoder frame sent more than this many ticks
# before the tick it would act on (>= 1; 1 = the answer to the last frame) is refused and
# counted (stats: stale_commands), and the next Encoder frame carries the STALE_COMMANDS status
# bit. The controller answers within 2 periods (max_feedback_age_periods), so 3 refuses only
# answers that took a detour: a burst after a stall, a slow gateway. The age is known here
# only, where the sample was taken: a frame delayed before the controller's receive stamp
# (faults.delay_periods) looks fresh there.
stale_command_periods: 3.0

# EMULATOR_STATUS frame rate in Hz (> 0, at most the tick rate 1e6/period_us).
status_rate_hz: 20.0

# true: send an EMULATOR_DEBUG frame each tick with the perturbation xi and the applied force
# (recorded by otsm-trace; doubles the emulator's bus load).
debug_frames: true

faults:
  # Deliberate fault injection, to exercise the controller's validation and watchdogs.
  # All off by default.
  drop_fraction: 0.0            # probability [0, 1] that an ENCODER frame is not sent
  delay_periods: 0              # send ENCODER frames this many ticks late (integer >= 0)
  corrupt_crc_fraction: 0.0     # probability [0, 1] that a frame's CRC is corrupted
  repeat_counter_fraction: 0.0  # probability [0, 1] that a frame repeats the previous alive counter
  silent_at_s: null             # seconds after start when the emulator stops sending (null: never)
  silent_for_s: 0.0             # seconds it stays silent (>= 0); 0: for the rest of the run
  flood_rate_hz: 0.0            # flood the bus with frames of flood_id at this rate (Hz, 0: off)
  flood_id: 0x7FF               # 11-bit CAN id of the flood frames (0..0x7FF)
  ignore_commands: false        # true: ignore FORCE_COMMAND frames (apply zero force)

bus:
  # As in controller.yaml: command line > CAN_INTERFACE / CAN_CHANNEL > these keys.
  interface: socketcan
  channel: vcan0
  bitrate: null         # bit/s or null; SocketCAN ignores it (set it with ip link)
  options: {}           # extra keyword arguments for can.Bus()

realtime:
  # As in controller.yaml. Without privileges each step only warns.
  enabled: true
  priority: 80          # SCHED_FIFO 1..99
  cpus: null            # CPU affinity list, e.g. [0], or null
  mlockall: true
  gc: freeze            # freeze, disable or 'off' (quoted)
  timer_slack_ns: 1     # ns >= 1, or null for the kernel default
  cpu_dma_latency_us: 0 # PM QoS held while running (us >= 0), or null to leave it alone
