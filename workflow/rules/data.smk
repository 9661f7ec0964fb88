# Data stages: prepare mesh -> render views -> label with the oracle -> index and summary.


rule prepare_object:
    input:
        source_mesh,
    output:
        mesh=OUT + "/objects/{object}/mesh.ply",
        surface=OUT + "/objects/{object}/surface.npz",
        info=OUT + "/objects/{object}/info.json",
    log:
        OUT + "/logs/prepare/{object}.log",
    benchmark:
        OUT + "/benchmarks/prepare/{object}.tsv"
    params:
        hydra=hydra_args,
        out=subpath(output.info, parent=True),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "{PY} -m nbv.prepare {params.hydra} object={wildcards.object} io.out={params.out} "
        "> {log} 2>&1"


rule render_views:
    input:
        mesh=rules.prepare_object.output.mesh,
    output:
        OUT + "/renders/{object}.npz",
    log:
        OUT + "/logs/render/{object}.log",
    benchmark:
        OUT + "/benchmarks/render/{object}.tsv"
    params:
        hydra=hydra_args,
    threads: 1
    resources:
        mem_mb=3000,
        runtime=20,
    shell:
        "{PY} -m nbv.views {params.hydra} object={wildcards.object} io.mesh={input.mesh} "
        "io.out={output} > {log} 2>&1"


rule label_oracle:
    input:
        renders=rules.render_views.output[0],
        surface=rules.prepare_object.output.surface,
    output:
        shard=OUT + "/shards/{object}.npz",
        sidecar=OUT + "/shards/{object}.json",
    log:
        OUT + "/logs/label/{object}.log",
    benchmark:
        OUT + "/benchmarks/label/{object}.tsv"
    params:
        hydra=hydra_args,
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    shell:
        "{PY} -m nbv.label {params.hydra} object={wildcards.object} io.renders={input.renders} "
        "io.surface={input.surface} io.out={output.shard} > {log} 2>&1"


rule dataset_summary:
    input:
        preset_shards,
    output:
        index=OUT + "/dataset/index.json",
        summary=OUT + "/dataset/summary.md",
    log:
        OUT + "/logs/dataset_summary.log",
    benchmark:
        OUT + "/benchmarks/dataset_summary.tsv"
    params:
        hydra=hydra_args,
        out=subpath(output.index, parent=True),
        shards=lambda wc, input: "[" + ",".join(input) + "]",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=10,
    shell:
        "{PY} -m nbv.summarize {params.hydra} 'io.shards={params.shards}' io.out={params.out} "
        "> {log} 2>&1"
