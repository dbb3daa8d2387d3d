# expect-key: debug_frames
# expect: expected true or false
mass: 0.1
force_bound: 1.0
debug_frames: sometimes
