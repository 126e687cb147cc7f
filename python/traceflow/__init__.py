"""TraceFlow for Python policy runtimes (docs/python.md).

    import traceflow
    sidecar = traceflow.Sidecar.from_config("sidecar.json")
    client = traceflow.Client("tcp://127.0.0.1:5555")

The C++ extension ``traceflow._core`` does the work. torch is imported only by
``traceflow.torch``, on demand.
"""

# The build tree keeps the extension and the generated protobuf modules in
# <build>/python/traceflow/ while the .py files stay in <src>/python/traceflow/: with both
# folders on sys.path, extend_path joins them into one package (docs/python.md).
import pkgutil

__path__ = pkgutil.extend_path(__path__, __name__)

from traceflow.errors import TraceFlowError  # noqa: E402  (before _core: it raises this type)
from traceflow import _core  # noqa: E402
from traceflow.config import ChunkShape, GuidanceConfig  # noqa: E402
from traceflow.client import Client, from_tensor, to_tensor  # noqa: E402
from traceflow.sidecar import RetrievalResult, Sidecar  # noqa: E402

GuidanceField = _core.GuidanceField

__all__ = ["TraceFlowError", "GuidanceConfig", "ChunkShape", "GuidanceField", "Client", "Sidecar",
           "RetrievalResult", "to_tensor", "from_tensor"]
__version__ = "0.1.0"
