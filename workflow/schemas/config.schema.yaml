$schema: "https://json-schema.org/draft/2020-12/schema"
description: nbv workflow configuration
type: object
properties:
  preset:
    type: string
    enum: [quick, paper]
  meshes:
    type: [string, "null"]
  settings:
    type: string
    enum: [quick, paper]
  evaluate:
    enum: [shipped, trained, null]   # with meshes= only (nbv.folders.check_evaluate)
  objects:
    type: [array, "null"]
    items:
      type: string
      pattern: "^[A-Za-z0-9][A-Za-z0-9._-]*$"
  hydra:
    type: [array, string]
    items:
      type: string
  name:
    type: [string, "null"]
    pattern: "^[A-Za-z0-9_-]+$"   # and not quick/paper (nbv.folders.check_name)
  models:
    type: [array, "null"]
    minItems: 1
    uniqueItems: true
    items:
      type: string
      pattern: "^[A-Za-z0-9_]+$"   # each a conf/model/ name (nbv.workflow.check_models)
  epochs:
    type: [integer, "null"]
    minimum: 1
  threads_train:
    type: integer
    minimum: 1
  gpus_train:
    type: integer
    minimum: 0
required: [preset, models]
additionalProperties: false
