"""Pipeline tooling: the stage registry and command line (:mod:`~stages.tooling.pipeline`),
the stage-notebook generator (:mod:`~stages.tooling.notebooks`), the parameter profiles
(:mod:`~stages.tooling.profiles`) and the layer / import-graph check
(:mod:`~stages.tooling.architecture`)."""
