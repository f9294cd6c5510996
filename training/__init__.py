"""Codec training, the only package that imports torch: record closed-loop plans, train the paper's codecs, export ONNX.

    dmpc train build --quick --out build/models-quick     # the whole pipeline in about a minute

The offline pipeline of `dmpc train` is main.py on config.py, record.py, models.py, train.py, export.py (with its
parity check) and recover.py (weights.npz read back from shipped graphs); evaluate.py and bench.py measure the
codecs. The live codec trainer (services/codec_trainer/) trains with live.py and writes its versions with
bundle.py. Bundles are served by services/codec_server/, not from here.
"""
