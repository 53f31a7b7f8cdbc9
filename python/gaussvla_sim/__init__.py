"""Python side of gaussvla: Meta-World datasets in LeRobot v3.0 format and closed-loop
evaluation against the policy server. `observation` and `tasks` need only numpy; importing
`metaworld_env` needs the simulator (and sets MUJOCO_GL=egl unless it is set)."""
