"""2D marker endpoint identification in kV projections (the paper's section 2.1.1).

The steps, one module each: :mod:`.roi` (1, ROI), :mod:`.filters` (2, Laplacian; 3,
oriented template matching), :mod:`.groups` (4, marker group candidates and the threshold
loop), :mod:`.endpoints` (5, final groups and endpoints, with sub-pixel refinement; 6,
correspondence), :mod:`.pipeline` (all steps for an image and for a folder),
:mod:`.readers` (DICOM and TIFF/PNG folders) and :mod:`.figures` (the Fig. 3 panels).
OpenCV and pydicom are imported inside the functions that need them.
"""

from .pipeline import (
    DetectionRun,
    DetectorSettings,
    FrameDetection,
    detect_images,
    identify_endpoints,
    write_detections,
)
from .readers import ImageFrame, read_image_folder

__all__ = [
    "DetectionRun",
    "DetectorSettings",
    "FrameDetection",
    "ImageFrame",
    "detect_images",
    "identify_endpoints",
    "read_image_folder",
    "write_detections",
]
