"""Our implementation of the pi3X geometry teacher (yyfz/Pi3, class Pi3X), loading the released
yyfz233/Pi3X `model.safetensors` directly. Each file says which upstream file it follows."""

from .checkpoint import CheckpointError, LoadReport, inspect_checkpoint, load_checkpoint
from .config import Pi3XConfig
from .model import Pi3XNet
from .outputs import local_points
from .teacher import Pi3XTeacher

__all__ = [
    "CheckpointError",
    "LoadReport",
    "Pi3XConfig",
    "Pi3XNet",
    "Pi3XTeacher",
    "inspect_checkpoint",
    "load_checkpoint",
    "local_points",
]
