"""The codec trainer: record closed-loop plans, train the paper's codecs, export ONNX, serve bundles.

    dmpc train build --quick --out build/models-quick     # the whole pipeline in about a minute
"""
