"""Choosing libLLVM for Dr.Jit before drjit is imported."""

import os

import pytest

from apap_mi._llvm import ENV_VAR, LLVMNotFoundError, configure_libllvm, find_libllvm, llvm_version


def _touch(d, name, link_to=None):
    p = d / name
    if link_to:
        p.symlink_to(link_to)
    else:
        p.write_bytes(b"\x7fELF")
    return p


def test_version_parsing_of_debian_names():
    assert llvm_version("/usr/lib/libLLVM-14.0.6.so.1") == (14, 0, 6)
    assert llvm_version("libLLVM-15.so.1") == (15,)
    assert llvm_version("libLLVM.so.19.1") == (19, 1)
    assert llvm_version("libLLVM-19.so") == (19,)
    assert llvm_version("libLLVM.so") is None
    assert llvm_version("libLLVMSupport.so") is None


def test_picks_newest_at_least_16(tmp_path):
    _touch(tmp_path, "libLLVM-15.so.1")
    _touch(tmp_path, "libLLVM.so.17.0")
    real = _touch(tmp_path, "libLLVM.so.19.1")
    _touch(tmp_path, "libLLVM-19.so", link_to=real)
    assert find_libllvm([str(tmp_path)]) == str(real.resolve())


def test_ignores_old_versions_only(tmp_path):
    _touch(tmp_path, "libLLVM-14.0.6.so.1")
    _touch(tmp_path, "libLLVM-15.so.1")
    assert find_libllvm([str(tmp_path)]) is None


def test_user_setting_wins(tmp_path):
    _touch(tmp_path, "libLLVM.so.19.1")
    mine = str(tmp_path / "libLLVM-mine.so")
    open(mine, "w").close()
    env = {ENV_VAR: mine}
    assert configure_libllvm(env, dirs=[str(tmp_path)], platform="linux") == mine
    assert env[ENV_VAR] == mine


def test_user_setting_that_is_no_file_is_an_error(tmp_path):
    _touch(tmp_path, "libLLVM.so.19.1")
    with pytest.raises(LLVMNotFoundError, match="is not a file"):
        configure_libllvm({ENV_VAR: str(tmp_path / "missing.so")}, dirs=[str(tmp_path)], platform="linux")


def test_sets_environment(tmp_path):
    real = _touch(tmp_path, "libLLVM.so.18.1")
    env = {}
    assert configure_libllvm(env, dirs=[str(tmp_path)], platform="linux") == str(real.resolve())
    assert env[ENV_VAR] == str(real.resolve())


def test_clear_error_when_missing(tmp_path):
    _touch(tmp_path, "libLLVM-15.so.1")
    with pytest.raises(LLVMNotFoundError, match="apt-get install libllvm19"):
        configure_libllvm({}, dirs=[str(tmp_path)], platform="linux")


def test_other_platforms_untouched(tmp_path):
    env = {}
    assert configure_libllvm(env, dirs=[str(tmp_path)], platform="darwin") is None
    assert ENV_VAR not in env


def test_package_import_configured_drjit():
    import drjit as dr

    assert os.environ.get(ENV_VAR)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    assert dr.detail.llvm_version()[0] >= 16
