"""The device runtime: NumPy, OpenCV and ONNX Runtime only.

``ranger`` (the ``Ranger``: frame in, ``RangeResult`` out), ``model_file`` (the one ONNX file
and its validated metadata), ``threads`` (the runtime's thread settings).
"""
