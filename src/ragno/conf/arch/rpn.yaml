# R-AGNO-RPN (PAPER.md "Network"), composed from the backbone, encoder, fusion and merge groups.
name: rpn
