"""The learner itself: the environment types, the MLPs, confidence, exploration, the state space and the
baselines. It imports only `confsm.config` (the typed configuration) and numpy/torch: no robot, no run folder."""
