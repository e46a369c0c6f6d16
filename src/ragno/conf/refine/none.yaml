# No second stage: the RPN's axis-aligned squares are the output (the paper's presets' default).
name: none
_target_: null
