"""Learn behaviour characterizations on a source domain (SPEC §6).

Not implemented yet: BC learning (I2S, XS, autoencoder) is the subject of a later
issue. Today this script says so and exits with status 2.
"""

import sys

if __name__ == "__main__":
    print("error: train.py is not implemented yet (BC learning: I2S, XS, autoencoder); "
          "see README 'Status'", file=sys.stderr)
    sys.exit(2)
