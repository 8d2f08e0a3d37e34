"""torch.utils.data of the stand-in (see torch/__init__.py): the Dataset base class only."""
from torch import placeholders


class Dataset:
    """robomimic's SequenceDataset derives from this; torch's own adds nothing it uses."""


__getattr__ = placeholders("torch.utils.data.")
