"""LIBERO rollout evaluation under the paper's protocol (openpi's examples/libero/main.py): trials
run by client processes on this machine or as Ray tasks, each asking a policy server for actions
over the websocket protocol; one JSON line per finished trial, resumable; reports with Wilson
intervals, bar charts and videos. Imports cache_schemas, libero_sim and serving (never the trainer
or a teacher): the policy is reached only through the server."""
