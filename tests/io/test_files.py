"""Where a table may be written: check_target refuses each kind of bad target by its own reason."""

import pytest

from gpi_jax.io.files import check_target


def test_a_folder_is_named_as_what_a_table_never_replaces(tmp_path):
    with pytest.raises(ValueError, match="exists and is not a regular file"):
        check_target(tmp_path)
    with pytest.raises(ValueError, match="exists and is not a regular file"):
        check_target(tmp_path, force=True)


def test_a_name_under_a_file_and_a_name_too_long_are_refused_by_their_reasons(tmp_path):
    above = tmp_path / "a_file"
    above.write_text("x")
    with pytest.raises(ValueError, match="lies under .*which is not a directory"):
        check_target(above / "t.h5")
    with pytest.raises(ValueError, match="cannot be written|too long"):
        check_target(tmp_path / ("n" * 300 + ".h5"))


def test_a_new_name_in_a_folder_not_yet_made_is_fine(tmp_path):
    check_target(tmp_path / "new" / "t.h5")  # the writers create the folder
