"""common: helpers shared by every package — crash-safe file output (``common.atomic``),
configuration dataclasses from YAML and the command line (``common.config``), and the CPU
thread warm-up (``common.threads``). It imports nothing of the project, so that ``recon``,
``segmentation``, ``splatting`` and ``stillsplat`` can all depend on it.
"""
