"""Drive a LeRobot robot from `gaussvla serve`: observations mapped to the server's keys, action
chunks executed at the control rate under safety rules (joint limits, a maximum change per step,
hold on stale chunks, errors, disconnects and Ctrl-C). `python/run_robot.py` is the command;
docs/robot.md the guide."""
