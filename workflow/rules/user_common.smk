# Helpers of the rules of evaluate=shipped (user.smk, which includes this file): the accepted
# meshes of the user's folder, their evaluation folders, the shipped network's arguments.


def shipped_objects(wildcards):
    """The meshes of the user's folder that the screening accepted (checkpoint screen_meshes)."""
    return nw.accepted_objects(
        checkpoints.screen_meshes.get(preset=data_of(wildcards.preset)).output[0])


def shipped_evals(wildcards):
    return expand(
        "results/{preset}/shipped/eval/{object}/summary.json",
        preset=wildcards.preset,
        object=shipped_objects(wildcards),
    )


def shipped_args(wildcards, input):
    """The shipped network as `nbvnet_shipped` and the planners beside it (nw.user_planners)."""
    return folders.quote([f"++eval.models.{nbench.SHIPPED}={input.shipped}",
                          nw.user_planners(wildcards.preset, config)])


def shipped_planners(wildcards):
    return folders.quote([nw.user_planners(wildcards.preset, config)])
