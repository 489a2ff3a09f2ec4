"""The toy unit's Lava Process and ProcessModel (alone in this folder: Lava imports every
module beside a Process while it looks for its models)."""
