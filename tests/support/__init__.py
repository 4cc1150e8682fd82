"""The test suite's helpers (no tests here): synthetic and replica datasets, builds and their
digests, the command lines as a user runs them, tiny training runs, fake and real policy servers.
Test modules import these; no test module imports another."""
