"""The web viewer (``drnerf view``, ``drnerf train --viewer``), built on viser.

- :mod:`drnerf.viewer.geometry`: camera conversions and scene pieces (pure numpy);
- :mod:`drnerf.viewer.display`: rendered arrays -> the image the browser shows;
- :mod:`drnerf.viewer.samples`: one batch's rays, samples and weights;
- :mod:`drnerf.viewer.app`: the server (dataset scene, live render, controls);
- :mod:`drnerf.viewer.training`: the object the trainer calls between steps.
"""
