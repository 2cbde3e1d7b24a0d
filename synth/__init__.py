"""The synthetic world with exact ground truth: the project's embedded default data.

- ``catalogue``: 46 car models (9 body types) with exact dimensions and shape parameters.
- ``carshape``: a model as convex solids; ``render``: vectorised ray casting and shading of cars,
  ``render_car_crop`` for lone-car photos; ``scene``: streets (road, kerbs, sidewalks, facades,
  hedges) with posed cars, ``render_scene`` -> image, z-depth, road mask, visible/amodal car masks.
- ``camera``: pinhole cameras, KITTI intrinsics scaled to any size, frame conventions.
- ``lsp_synth`` (``lsp-synth``): a car photo set in the DVM-CAR release layout.
- ``fumet_synth`` (``fumet-synth``): driving sequences in the KITTI raw layout with depth, masks and
  heights; ``kitti_object_synth``: a KITTI-object-format evaluation set, written with the format
  code of ``lsp.data.kitti_object``.
"""
