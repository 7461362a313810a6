import sys

from train import ddp
from train.distill.cli import main

sys.exit(ddp.run(main))
