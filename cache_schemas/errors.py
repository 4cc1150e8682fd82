"""Errors a user can act on. Each message is one line that names the problem; the CLIs print it and
exit non-zero instead of showing a traceback."""


class G3VLAError(Exception):
    """Base of every error that is the input's fault rather than a bug."""


class CacheError(G3VLAError):
    """The cache is missing, malformed, incomplete, or belongs to another dataset or build."""


class DatasetError(G3VLAError):
    """The dataset, its profile, or its calibration cannot be used as asked."""


class TeacherError(G3VLAError):
    """A teacher cannot be built (unknown name, bad checkpoint)."""
