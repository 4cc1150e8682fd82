"""The process runtime every package shares, where every process is started: supervised child
processes (named, dying with their parent, a death reported as one line), command children, a
group of cooperating processes, a pool of task workers, and the Ray session a run uses."""
