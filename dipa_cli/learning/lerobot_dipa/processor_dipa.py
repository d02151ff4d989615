"""The ``dipa`` policy's pipelines: batching and device only; the system normalises its own inputs."""

from __future__ import annotations

from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines


def make_dipa_pre_post_processors(config, dataset_stats=None):
    steps = make_default_policy_processor_steps(config, None)
    return make_policy_processor_pipelines(input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device],
                                           output_steps=[steps.to_cpu])
