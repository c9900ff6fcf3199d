"""Tools that work on a robot, not on a learner: `record` (a live robot or a run folder to MCAP), `replay`
(MCAP back onto a bus) and `view` (a live Rerun view). They talk to the robot through the drivers only."""
