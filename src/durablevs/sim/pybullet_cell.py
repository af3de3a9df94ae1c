"""MERGE-COMPAT: the old module of the PyBullet cells, now the package ``durablevs.sim.pybullet``
(``client``, ``robots``, ``cell``, ``collection``). cli/, control/, experiments/ and sim/servo_cell.py import
these names from here until the merge points them at the new modules; then this file goes."""

from durablevs.sim.pybullet.cell import (  # noqa: F401
    ROI_MARGIN_PX,
    PyBulletCell,
    datasheet_intrinsics,
    default_cameras,
    make_pybullet_cell,
)
from durablevs.sim.pybullet.client import (  # noqa: F401
    CameraSpec,
    PyBulletClient,
    URDFKinematics,
    intrinsics_from_projection,
    movable_chain,
    project_points,
    projection_from_intrinsics,
    tinyrenderer_pixel_offset,
    view_matrix,
)
from durablevs.sim.pybullet.collection import collect_dataset, overlay  # noqa: F401
from durablevs.sim.pybullet.robots import (  # noqa: F401
    ASSETS,
    ROBOTS,
    URDFRobotSpec,
    cube_axes,
    cube_layout,
    marker_corners_local,
)

make_cell = make_pybullet_cell  # old name (cli/demo.py)
