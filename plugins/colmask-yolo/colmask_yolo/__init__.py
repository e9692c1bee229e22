"""colmask-yolo: the ``yolo-box`` baseline segmenter (Ultralytics YOLO, AGPL-3.0).

Importing this package is cheap: Ultralytics loads when the segmenter is built,
offline and with a private settings folder (``colmask_yolo.segmenter.import_ultralytics``).
"""

__version__ = "0.1.0"
