"""torch.nn.functional of the stand-in (see torch/__init__.py): placeholders that raise when called."""
from torch import placeholders


__getattr__ = placeholders("torch.nn.functional.")
