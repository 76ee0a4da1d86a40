"""LeRobotDataset v3.0 and v2.1: read into the project's DemoSet, write v3.0.

- `read_lerobot(folder or repo id, episodes, key_map)`: sdp.data.lerobot.reader
- `write_lerobot(demos, folder)`: sdp.data.lerobot.writer
- `import_to_hdf5(source, out.hdf5)`: the two steps of `sdp datasets import` (read, then write the
  robomimic HDF5 that the rest of the project reads); sdp.data.lerobot.convert runs it in a child
  process under a memory limit for uploads, archives (zip, tar) included.

Only pyarrow and PyAV are used (the `lerobot` package pins an older torch); the format follows
LeRobot's published dataset documentation. Nothing is downloaded: a repo id is the folder
$HF_LEROBOT_HOME/<repo_id>.
"""

from sdp.data.lerobot.meta import lerobot_home, resolve_root
from sdp.data.lerobot.reader import read_lerobot
from sdp.data.lerobot.writer import write_lerobot

__all__ = ["lerobot_home", "read_lerobot", "resolve_root", "write_lerobot"]
