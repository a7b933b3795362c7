"""Depth sources: a recording replay, DepthAI (OAK) stereo depth, OpenNI2 cameras.

Hardware SDKs are imported only when their source opens, so this package imports without them.
"""

from edgemocap.sources.base import SOURCE_SCHEMES, DepthSource, open_source, parse_source_spec

__all__ = ["SOURCE_SCHEMES", "DepthSource", "open_source", "parse_source_spec"]
