"""A stand-in for torch, for scripts/robomimic_check.py only (its torch-free mode).

robomimic 0.3.0's dataset loader (robomimic.utils.dataset.SequenceDataset) reads the HDF5 file with
h5py and numpy; torch appears in its imports (tensor_utils, obs_utils) and as the base class
torch.utils.data.Dataset, but no loading step calls it. The real torch wheel from PyPI brings the
CUDA libraries (~5 GB installed), more than a CI machine's disk can be counted on to hold, and
PyTorch's CPU index is not reachable from every machine. So when the CPU index does not answer,
the check runs robomimic's own loader with this module on the path instead of torch.

Nothing here computes anything: `torch.utils.data.Dataset` is an empty base class, `torch.Tensor` a
class that no object is an instance of (robomimic's tensor_utils dispatch on
`isinstance(x, torch.Tensor)`; the loader's values are numpy arrays, which are no torch.Tensor with
real torch either, so they take the same numpy branch), and every other attribute is a placeholder that raises as soon as it is called, so a loader path that
really needed torch makes the check fail loudly instead of passing by accident.
"""

FPV_STUB = True
__version__ = "0+fpvnet-stub"


class Tensor:
    """No object is a Tensor here: the loader's arrays are numpy's (see the module's text)."""

    def __init__(self, *args, **kwargs):
        raise RuntimeError("robomimic_check: torch.Tensor was made, but the torch-free mode has no torch")


class _Unavailable:
    def __init__(self, name):
        self._name = name

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Unavailable(self._name + "." + attr)

    def __call__(self, *args, **kwargs):
        raise RuntimeError(
            "robomimic_check: %s was called, but the torch-free mode has no torch "
            "(scripts/robomimic_stub); install torch in .venv-robomimic to check this path" % self._name)

    def __repr__(self):
        return "<torch stand-in %s>" % self._name


def placeholders(prefix):
    """A module-level `__getattr__` that answers every public name under `prefix` with a placeholder."""

    def module_getattr(attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Unavailable(prefix + attr)

    return module_getattr


__getattr__ = placeholders("torch.")


from . import nn, utils  # noqa: E402,F401  (import torch.utils.data / torch.nn.functional work)
