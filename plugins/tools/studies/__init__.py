"""The ``edge bench`` studies: each module has ``main(args) -> int`` and writes to ``args.out``."""
