"""Errors a user can act on. Each message is one line that names the problem; the CLIs print it and
exit non-zero instead of showing a traceback."""

_WORKER_TRACEBACK = "\nOriginal Traceback"


class G3VLAError(Exception):
    """Base of every error that is the input's fault rather than a bug."""

    def __init__(self, message: str = ""):
        super().__init__(_users_line(str(message)))


class CacheError(G3VLAError):
    """The cache is missing, malformed, incomplete, or belongs to another dataset or build."""


class DamagedCacheError(CacheError):
    """Bytes of a finished cache are no longer the bytes that were written (a checksum, a size or a
    file does not match): the message names the cache, the array, the shard and the repair command."""


class DatasetError(G3VLAError):
    """The dataset, its profile, or its calibration cannot be used as asked."""


class TeacherError(G3VLAError):
    """A teacher cannot be built (unknown name, bad checkpoint)."""


def _users_line(message: str) -> str:
    """The one line for the user. torch's DataLoader re-raises a worker's exception in the main
    process as `type(text)`, where text is the worker's whole traceback ending in
    `module.Type: message`; that last line's message is what the user must see."""
    if _WORKER_TRACEBACK not in message:
        return message
    last = message.rstrip().splitlines()[-1]
    return last.split(": ", 1)[1] if ": " in last else last
