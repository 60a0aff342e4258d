"""Applications built on the runtime: sequences and positions.

``tracking`` (a sequence of frames to a cleaned trajectory), ``trajectory`` (the GFV paper's
gate and smoothers), ``pose_fusion`` (temporal pose fusion over a sliding window),
``locate`` (several markers to a camera position), ``demo`` (the end-to-end demo).
"""
