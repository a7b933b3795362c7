"""edgemocap: markerless full-body motion capture from a single depth camera, on a CPU.

Pipeline (one module or subpackage per stage, data flowing one way):

    sources -> segmentation -> forest -> markers -> knn -> prior -> solver -> sinks

`edgemocap.tracker.Tracker` wires the stages; sources and sinks are the only code that touches
devices, files and sockets.
"""

__version__ = "0.1.0"

CMU_CREDIT = (
    "The data used in this project was obtained from mocap.cs.cmu.edu. "
    "The database was created with funding from NSF EIA-0196217."
)
