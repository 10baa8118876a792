"""Pictures of instances and datasets: contact sheets, dataset grids, point clouds.

Pure numpy + Pillow (no matplotlib, no GPU):

- ``data``   finds and reads instances / datasets (``PreviewError`` names the file);
- ``draw``   fonts, colour maps, scale bars, text and histograms on PIL images;
- ``points`` the union point cloud of an instance, a z-buffered splatting renderer, PLY;
- ``sheet``  the instance contact sheet and the dataset grid (with their layouts);
- ``html``   a self-contained WebGL / canvas-2D orbit viewer of a point cloud.

``shapenetcoco.preview`` is the command line on top.
"""
