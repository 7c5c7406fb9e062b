"""DiM-WAM: a world action model with Diverse Historical Event Memory (the model package; no pipeline imports).

Public names, imported on first use (so `import dimwam.observation` needs no torch):

    WorldActionModel, StreamingPolicy      the world action model and its closed-loop policy (wam.py, stream.py)
    BCPolicy                               the behaviour-cloning reference (bc.py)
    ImageAutoencoder                       the frozen image encoder (encoder.py)
    DHEM, MemoryState, write_events        the memory and Algorithm 1 (memory.py)
    Preset, get_preset, override           configurations and the named presets (config.py)
    DimwamError                            the user-facing error (errors.py)
"""
from dimwam.exports import lazy_exports

_EXPORTS = {
    "WorldActionModel": "dimwam.wam", "StreamingPolicy": "dimwam.stream", "BCPolicy": "dimwam.bc",
    "ImageAutoencoder": "dimwam.encoder", "DHEM": "dimwam.memory", "MemoryState": "dimwam.memory",
    "write_events": "dimwam.memory", "Preset": "dimwam.config", "get_preset": "dimwam.config",
    "override": "dimwam.config", "DimwamError": "dimwam.errors",
}
__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports("dimwam", _EXPORTS)
