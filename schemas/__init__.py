"""The wire, defined once: message models, key expressions and the binary encoding (DESIGN section 6).

    python -m schemas.export      # regenerates schemas/json/*.json from the models

Every service imports this package; it imports neither the core (`dmpc/`) nor the services.
"""
