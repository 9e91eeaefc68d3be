"""What every role process shares outside the algorithm: logging that survives a full disk,
stop signals, dying with its supervisor, exit statuses (`runtime.process`) and the flock(2)
locks of a run folder (`runtime.locks`). Imports nothing of the project: mvd/ stays the
algorithm, and actors/, learner/ and deploy/ all use this."""
