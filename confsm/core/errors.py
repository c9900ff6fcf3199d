"""What the learner raises for a run to stop on (light: the CLI catches it without importing torch)."""


class TrainingDiverged(RuntimeError):
    """Fits of a task diverged at every rate `network.diverged_fits_stop` times in a row: the run stops."""
