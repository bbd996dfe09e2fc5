"""apap_mi: As-Plausible-As-Possible mesh deformation (Yoo et al., CVPR 2024) on Mitsuba 3 / Dr.Jit."""

from apap_mi._llvm import LLVMNotFoundError as _LLVMNotFoundError
from apap_mi._llvm import configure_libllvm as _configure_libllvm

# Must run before anything imports drjit (Dr.Jit reads the variable once, at initialisation).
try:
    _configure_libllvm()
except _LLVMNotFoundError:
    pass  # raised again, with its instructions, where Dr.Jit is first needed (_llvm.require_libllvm)

__version__ = "0.1.0"
