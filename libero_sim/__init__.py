"""Everything that drives the LIBERO simulator (robosuite + MuJoCo, headless): environment and asset
set-up (on first use, never on import), cameras and state read from the simulator in the camera
contract, the scripted pick-and-place policy, the recorder and the demonstration replay (both write
LeRobot v3 datasets). Imports only `cache_schemas`; the pipeline records with it and the evaluation
rolls out with it."""
