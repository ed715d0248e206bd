"""Runs of tests/test_deep_ddp.py under torchrun (``python -m torch.distributed.run … ddp_job.py SPEC``).

SPEC (JSON): ``shards``, ``config`` (TrainConfig overrides of the tiny preset), ``keep_prob``
(of the tiny model) and ``runs``: ``[{"out", "stop_after", "resume"}, …]`` trained one after the
other by every rank of the job with synchronised batch norm.
"""

import dataclasses
import json
import sys


def main() -> int:
    spec = json.loads(sys.argv[1])
    import torch

    torch.set_num_threads(1)
    from kittiodom.estimators.deep.config import preset, train_config
    from kittiodom.estimators.deep.distributed import from_environment
    from kittiodom.estimators.deep.train import train

    ddp = from_environment(sync_batchnorm=True)
    ddp.start(torch.device("cpu"))
    model = dataclasses.replace(preset("tiny"), keep_prob=spec["keep_prob"])
    config = train_config("tiny", **spec["config"])
    try:
        for run in spec["runs"]:
            train(spec["shards"], run["out"], config, model_config=model, stop_after=run.get("stop_after"),
                  resume=run.get("resume", False), show_progress=False, replicas=ddp)
    finally:
        ddp.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
