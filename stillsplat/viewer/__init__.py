"""Interactive viser viewer for a reconstruction folder (``apps/view.py``) or a bare 3DGS PLY.

    scene = load_viewer_scene("out/demo", ViewerConfig())
    viewer = Viewer(scene, ViewerConfig(port=8080))

``load`` reads the files (no viser), ``app`` builds the viser scene and panel, ``browser`` drives
headless Chromium for screenshots and tests.
"""

from stillsplat.viewer.app import Viewer
from stillsplat.viewer.load import ViewerConfig, ViewerInputError, ViewerScene, load_viewer_scene

__all__ = ["Viewer", "ViewerConfig", "ViewerInputError", "ViewerScene", "load_viewer_scene"]
