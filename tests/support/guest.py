"""What the vcan tests must allow for in the one-CPU UML guest (and only that)."""

# The guest stalls hold the last command for up to ~55 ms: the axis then runs off by up to
# (U + Fc)/m * tau^2 / 2 = 15 * 0.055^2 / 2 = 0.023, out of the default 1e-2 band, and the bench
# rightly calls such a run "not settled" (it left the band). Bench tests that are about the
# bench, not about the guest's timing, judge settling with a band the guest can hold.
GUEST_TOL = ("--tol", "0.05")
