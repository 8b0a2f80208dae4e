"""stillsplat: static-scene Gaussian Splatting from videos with moving objects removed.

Packages, from the bottom up: ``common`` (crash-safe IO, configuration, threads), ``recon``
(tracks, cameras, depth), ``segmentation`` (dynamic masks), ``splatting`` (rasterizer and
trainer); this package is on top of them: the pipeline, its stages, the benchmarks and the viewer.
"""

__version__ = "0.1.0"
