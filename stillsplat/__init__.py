"""stillsplat: static-scene Gaussian Splatting from videos with moving objects removed.

Packages: ``recon`` (tracks, cameras, depth), ``segmentation`` (dynamic masks),
``splatting`` (rasterizer and trainer); this package holds the glue shared by the apps
(configuration, crash-safe IO, the pipeline).
"""

__version__ = "0.1.0"
