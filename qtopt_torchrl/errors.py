"""The one exception users see: a one-line message that names the problem and the fix."""


class ConfigError(ValueError):
    """Bad user input (config value, env id, dataset path). ``run.py`` prints it as one line."""


class RunStopped(RuntimeError):
    """A run that cannot go on (divergence: ``trainer.TrainingDiverged``; a lost Ray buffer or worker):
    ``run.py`` prints it as one line, which says what is on disk and how to continue."""


class RunInterrupted(RunStopped):
    """Ctrl-C (SIGINT) during a run: ``run.py`` prints it as one line (where the run stopped, which checkpoint is
    intact, the command that resumes it) and exits 130, the shell's code for an interrupt."""
