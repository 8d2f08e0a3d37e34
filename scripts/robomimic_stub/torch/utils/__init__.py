"""torch.utils of the stand-in (see torch/__init__.py)."""
from . import data  # noqa: F401
