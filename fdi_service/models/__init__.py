"""The vessel models that filter descriptors name, and their model-kind registry.

Pure numpy (and the Numba kernel of the filter bank): the service runs them as twins of a
filter and derives their ARMAX forms; the simulator imports them from here.
"""

from .kinds import MODEL_KINDS, LinearModel, ModelKind, model_kind

__all__ = ["MODEL_KINDS", "LinearModel", "ModelKind", "model_kind"]
