"""torch.nn of the stand-in (see torch/__init__.py): placeholders that raise when called."""
from torch import placeholders
from . import functional  # noqa: F401


__getattr__ = placeholders("torch.nn.")
