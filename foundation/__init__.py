"""The bottom layer: what the subsolvers and the partitioned framework both
need and neither owns -- the DOLFINx version shim (:mod:`compat`), the mesh
tag table (:mod:`tags`), the seed's parameter table (:mod:`parameters`), the
denticulate ligaments' data (:mod:`ligaments`), the mesh generators' modes,
dimensions and options (:mod:`generator_tables`), the time signals that drive the model (:mod:`signals`) and the interface-field
table (:mod:`interface_fields`). It imports neither ``subsolvers`` nor
``partitioned`` nor ``couplers``."""
