"""The choices the evaluation commands accept, in a module that imports nothing, so that ``dvs --help`` can list
them without loading numpy or torch (the runners in ``servo_eval`` and ``online_eval`` read the same names)."""

# dvs servo-eval --env: synthetic cells (env -> robot) and PyBullet cells; --methods
SYNTH_ENVS = {"synth-ur5": "ur5", "synth-xarm6": "xarm6", "synth-iiwa7": "iiwa7"}
PYBULLET_ENVS = ("ur5", "xarm6", "panda")
METHODS = ("dvs", "dvs-gradient", "ibvs")

# dvs online-eval --scenario ("all" = the first four)
SCENARIOS = ("camera-moved", "camera-added", "new-marker", "links-changed", "unchanged", "servo-bump")

# dvs zoo-eval --families: the default families (any zoo family works, see durablevs.sim.zoo.FAMILIES)
ZOO_FAMILIES = ("ur5", "xarm6", "iiwa7", "random6", "random7", "planar", "scara", "gantry")
