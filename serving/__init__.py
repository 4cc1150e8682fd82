"""The policy wire protocol shared by servers and clients (openpi's websocket protocol): the
msgpack codec for numpy arrays, the observation keys and metadata, the batching server loop, and a
client. Imports only `cache_schemas`; `serving/cli.py` (`g3vla-serve`) is the one place that
chooses a policy (a trained run, or the scripted LIBERO policy)."""
