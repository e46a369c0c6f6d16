# No ground-truth sampling (the paper's training; every preset's default).
enabled: false
