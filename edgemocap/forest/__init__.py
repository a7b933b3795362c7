"""Per-pixel body-part classification by a randomized decision forest (Shotton et al. 2011).

features: depth-difference features and the candidate feature table.
model: the flat exported forest, its .npz file, export from scikit-learn.
kernel: the parallel per-pixel traversal.
train: sampling pixels from labelled depth images and fitting with scikit-learn.
"""

from edgemocap.forest.features import (
    BACKGROUND_DEPTH_M,
    FEATURE_CLIP_M,
    FeatureTable,
    feature_matrix,
    make_feature_table,
    probe_image,
)
from edgemocap.forest.kernel import ForestWorkspace, PartProbabilities, classify_pixels
from edgemocap.forest.model import Forest, export_sklearn_forest, load_forest, save_forest

__all__ = [
    "BACKGROUND_DEPTH_M", "FEATURE_CLIP_M", "FeatureTable", "Forest", "ForestWorkspace",
    "PartProbabilities", "classify_pixels", "export_sklearn_forest", "feature_matrix",
    "load_forest", "make_feature_table", "probe_image", "save_forest", "warmup",
]


def warmup(leaf_dtypes=None) -> None:
    """Compile every forest kernel on tiny inputs, for forests with these leaf dtypes (default:
    all that `quantise_leaves` makes)."""
    from edgemocap.forest import features, kernel

    features.warmup()
    kernel.warmup(leaf_dtypes)
