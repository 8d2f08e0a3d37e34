"""torch.nn.functional of the stand-in (see torch/__init__.py): placeholders that raise when called."""
from torch import _Unavailable


def __getattr__(attr):
    if attr.startswith("__"):
        raise AttributeError(attr)
    return _Unavailable("torch.nn.functional." + attr)
