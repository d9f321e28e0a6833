"""The data-scaling study (``mmn.data_scaling``): recall of the learned descriptor against the
training data at one budget, to say which lever limits it.

    python benchmarks/study_data_scaling.py --dataset ~/.cache/mmn/worlds/small-seed0/dataset \\
        --out ~/.cache/mmn/studies/data-scaling --steps 800 \\
        --figure data/studies/data_scaling.png --json data/studies/data_scaling.json
    python benchmarks/study_data_scaling.py ... --table-only      # print what is done, train nothing

It prints one row per arm: places, traversals, D, pairs, volumes, steps, validation recall@1/@5 and
held-out recall@1/@5/@10 with the median rank; see ``mmn.data_scaling`` for the protocol. The
``dim-64`` and ``dim-256`` arms train the full set at another descriptor size (the paper's Table II;
notebook 05 shows them beside the ``all`` arm's D = 128):

    python benchmarks/study_data_scaling.py --dataset ... --out ... --steps 800 --arms dim-64 dim-256
"""

import sys

from mmn.data_scaling import main

if __name__ == "__main__":
    sys.exit(main())
