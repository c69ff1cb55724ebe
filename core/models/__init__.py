"""The model side of scoring and training: family adapters, the backend protocol, shared-prefix
sampling and tiny real models built offline.

- ``adapters``: prompts, answer conventions and the coordinate maps of each model family.
- ``protocol``: ``Request``, ``GenConfig``, the raw ``Completion``, the ``Backend`` protocol.
- ``hf`` (``TransformersBackend``), ``fake`` (``FakeBackend``), ``fingerprint``; ``backend``:
  ``load_backend`` (what ``--model`` names).
- ``sampling``: G samples per prompt from one prefill; teacher-forced log-probs.
- ``tiny``: ``build_tiny`` (``python -m core.models.tinymodel OUT --family internvl``).

Heavy imports (torch, transformers) happen inside the functions that need them, so importing the
package for the fake backend or the adapters stays cheap.
"""

from core.models.adapters import ADAPTERS, PROMPT_VERSION, Adapter, family_of, get_adapter
from core.models.backend import EMBEDDED_BASE, EMBEDDED_TINY, load_backend
from core.models.fake import FakeBackend
from core.models.hf import TransformersBackend
from core.models.protocol import Backend, BackendError, Completion, GenConfig, Request

__all__ = [
    "ADAPTERS",
    "EMBEDDED_BASE",
    "EMBEDDED_TINY",
    "PROMPT_VERSION",
    "Adapter",
    "Backend",
    "BackendError",
    "Completion",
    "FakeBackend",
    "GenConfig",
    "Request",
    "TransformersBackend",
    "family_of",
    "get_adapter",
    "load_backend",
]
