"""File formats and devices, host side: each reader validates its input and returns padded
NumPy arrays (plus masks) that the kernels take. Malformed input raises
:class:`jaxslam.errors.DataFormatError` naming the file and line.

Modules are imported on demand, e.g. ``from jaxslam.io import carmen``.
"""
