"""The live codec trainer service: `dmpc codec-trainer` or `python -m services.codec_trainer` (see main.py).

    dmpc codec-trainer --codec shred --train-every 10 --data build/codec-trainer --connect tcp/127.0.0.1:7447

It records the swarm's plans (dataset.py), trains its codec on them with the training round of training/live.py,
and puts each new version, written by training/bundle.py, on `codec-upload/<name>` for the codec server, which
stores and serves it (services/codec_server/). The offline pipeline (`dmpc train`) is training/.
"""
