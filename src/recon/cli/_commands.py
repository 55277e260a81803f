"""Import every command module so that it registers on :data:`recon.cli.main`."""

# Each line is owned by the module it imports; keep one import per line.
from . import field  # noqa: F401
from . import orbit  # noqa: F401
from . import imu  # noqa: F401
from . import batch  # noqa: F401
from . import watch  # noqa: F401
from . import calibrate  # noqa: F401
from . import run  # noqa: F401
from . import stages  # noqa: F401
from . import simulate  # noqa: F401
