"""The operator commands: what a person or a make target runs once, not a process of the deployment.

    dmpc --help          # cli.py, the front door: dispatches every subcommand, the services' among them

swarm.py (`dmpc swarm`: a local multi-process swarm), secure.py (`dmpc secure`: the swarm's credentials),
fleet.py (`dmpc fleet`: agents on Raspberry Pis), health.py (`dmpc health`: the containers' health checks),
dashboard.py (`dmpc dashboard check`) and codecs.py (`dmpc codecs`). They may use the services and the training;
only cli.py reaches into tools/ (`dmpc plot`, `dmpc reproduce`).
"""
