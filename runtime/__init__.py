"""The process runtime every package shares: supervised child processes (named, dying with their
parent, a death reported as one line), a pool of task workers, and the Ray session a run uses."""
