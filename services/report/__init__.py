"""`comdrive report`: the markdown pages under docs/results/, rendered from the JSON under results/."""
