"""The online corrector: a pure step function per cycle, its force and tracker correction and the safety rules."""
