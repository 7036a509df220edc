"""File formats: ROS 2 bags (``bags``), cupjax checkpoints (``checkpoint``) and the cup dataset's
files (``datasets``).  The core never imports this layer."""
