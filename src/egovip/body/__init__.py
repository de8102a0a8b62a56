"""The body model: egovip's skeleton on the anny parametric body (paper 4.1 and eq. 1-4).

``BodyModel.load()`` once, then ``rest(Shape)`` and ``pose(rest, root_pos, root_rot,
bone_rot)``; ``fit_shape`` (eq. 4) and ``render_contact_sheet`` build on them. anny's own
axes never leave this package (docs/body.md).
"""

from egovip.body.anny_model import (
    ANNY_BONE_DRIVERS,
    ANNY_BONE_PART,
    JOINT_SOURCES,
    R_EGO_ANNY,
    BodyModel,
    MeshTopology,
    PoseConfig,
    PosedBody,
    RestBody,
    Shape,
    age_in_years,
    check_shape_ranges,
    parse_shape_ranges,
    prepare_cache,
    remove_intermediate_files,
)
from egovip.body.render_sheet import render_contact_sheet, render_sheet_image
from egovip.body.shape_fit import (
    ShapeFit,
    ShapeFitConfig,
    fit_shape,
    fit_shape_from_posed,
    measured_bone_lengths,
)

__all__ = [
    "ANNY_BONE_DRIVERS",
    "ANNY_BONE_PART",
    "JOINT_SOURCES",
    "R_EGO_ANNY",
    "BodyModel",
    "MeshTopology",
    "PoseConfig",
    "PosedBody",
    "RestBody",
    "Shape",
    "ShapeFit",
    "ShapeFitConfig",
    "age_in_years",
    "check_shape_ranges",
    "fit_shape",
    "fit_shape_from_posed",
    "measured_bone_lengths",
    "parse_shape_ranges",
    "prepare_cache",
    "remove_intermediate_files",
    "render_contact_sheet",
    "render_sheet_image",
]
