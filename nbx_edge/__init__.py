"""nbx-edge: NeuralBlox neural volumetric mapping for micro aerial vehicles, on the CPU.

Public API (imported lazily so that `import nbx_edge` stays cheap):
    Edge, EdgeConfig   -- the map and its configuration (nbx_edge.edge, nbx_edge.config)
    connect(address)   -- client for a running `nbx-edge run --serve` query service
"""

__version__ = "0.1.0"
__all__ = ["Edge", "EdgeConfig", "connect", "__version__"]


def __getattr__(name):
    if name == "Edge":
        from nbx_edge.edge import Edge

        return Edge
    if name == "EdgeConfig":
        from nbx_edge.config import EdgeConfig

        return EdgeConfig
    if name == "connect":
        from nbx_edge.service import connect

        return connect
    raise AttributeError(f"module 'nbx_edge' has no attribute {name!r}")
