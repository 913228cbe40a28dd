"""Pipeline stages: pure functions of (config, typed input artifacts) -> typed artifact.

One module per stage (``preprocess``, ``coarse``, ``refine``, ``tracks``, ``dynamic``,
``export``; a large stage keeps its parts beside it: ``dynamic_model`` (graph, rest pose),
``dynamic_objective`` (the loss of a step), ``dynamic_eval`` (scoring against ground truth);
``prompt``/``prompt_key``, ``matting``/``matting_spec``), each
defining ``Inputs`` (a dataclass whose fields are named after the stages whose artifacts it
takes, plus ``input_path`` for the user's input), ``run(config, ctx, inputs)`` and
``load(stage_dir)``. ``context`` holds what a stage receives from the runner
(:class:`~pipeline.stages.context.StageContext`, checkpoints), ``progress`` the progress
events and sinks, ``training`` the learning-rate schedule and RNG state of the training
loops; ``errors``
the pipeline's root exception :class:`~pipeline.stages.errors.PipelineError` and its
subclasses, each with a machine-readable ``code``; ``artifacts`` the typed results of the
stages and their files (one codec place, the dynamic result's too); ``video_io`` and
``masks`` the decoding and masking helpers of preprocess.

Import direction: stages import ``pipeline.config`` and every layer below (geometry,
render, deform, losses, guidance, export, structures, conventions); the runner and the CLI
above import stages, never the other way round.
"""
