"""torch.nn of the stand-in (see torch/__init__.py): placeholders that raise when called."""
from torch import _Unavailable
from . import functional  # noqa: F401


def __getattr__(attr):
    if attr.startswith("__"):
        raise AttributeError(attr)
    return _Unavailable("torch.nn." + attr)
