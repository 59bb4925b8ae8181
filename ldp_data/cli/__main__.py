"""``python -m ldp_data.cli``: the same as the ``ldp-data`` command."""

from ldp_data.cli import main

if __name__ == "__main__":
    main()
