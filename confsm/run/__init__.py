"""A run: the epoch loop (`experiment`), the task threads (`task_loop`), the run folder and its sample
store, checkpoints and resume, figures, progress lines and the watch on the robot. It drives `confsm.core`
learners over any `Environment`; it never builds one (that is `confsm.compose`)."""
