"""scfusion-ti: real-time incremental 3D reconstruction with semantic scene completion.

The pipeline's stages live in sub-packages named after the data flow:
sensor -> frame -> mapping -> submap -> completion -> fusion -> crf -> mapping.
"""

__version__ = "0.1.0"
