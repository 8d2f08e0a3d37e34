"""torch.utils.data of the stand-in (see torch/__init__.py): the Dataset base class only."""
from torch import _Unavailable


class Dataset:
    """robomimic's SequenceDataset derives from this; torch's own adds nothing it uses."""


def __getattr__(attr):
    if attr.startswith("__"):
        raise AttributeError(attr)
    return _Unavailable("torch.utils.data." + attr)
