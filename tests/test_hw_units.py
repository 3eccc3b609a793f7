"""Raw <-> angle conversions the real backend relies on (twin.units), and the control tables."""

import numpy as np
import pytest

from hardware.control_table import MODELS, XL320, XL330_M077, Access, Area, fault_bit, model_name
from twin.rig import RigConfig
from twin.units import xl320_deg_to_step, xl320_step_to_deg, xl330_deg_to_step, xl330_step_to_deg


def test_xl320_conversion_ends_and_centre():
    # docs/sources.md: 0..1023 over 300 deg, centre 511.5, deg = (step - 511.5) / 3.41
    assert xl320_step_to_deg(0) == pytest.approx(-150.0, abs=0.01)
    assert xl320_step_to_deg(1023) == pytest.approx(150.0, abs=0.01)
    assert xl320_step_to_deg(512) == pytest.approx(0.5 / 3.41)
    assert xl320_deg_to_step(0.0) in (511, 512)
    assert xl320_deg_to_step(1000.0) == 1023 and xl320_deg_to_step(-1000.0) == 0


def test_xl320_round_trip_is_exact_on_every_step():
    steps = np.arange(1024)
    assert np.array_equal(xl320_deg_to_step(xl320_step_to_deg(steps)), steps)


def test_xl330_conversion_wraps_and_round_trips():
    assert xl330_step_to_deg(1024) == pytest.approx(90.0)
    assert xl330_step_to_deg(4096 + 1024) == pytest.approx(90.0)  # multi-turn values wrap
    assert xl330_step_to_deg(-1024) == pytest.approx(270.0)
    assert xl330_deg_to_step(360.0) == 0 and xl330_deg_to_step(-90.0) == 3072
    steps = np.arange(4096)
    assert np.array_equal(xl330_deg_to_step(xl330_step_to_deg(steps)), steps)


def test_rig_limits_and_home_convert_to_their_steps():
    rig = RigConfig()
    assert np.array_equal(xl320_deg_to_step(rig.joint_min_deg), rig.joint_min_step)
    assert np.array_equal(xl320_deg_to_step(rig.home_deg), rig.home_step)


def test_control_tables_hold_the_facts_registers():
    # docs/sources.md "Servos" table.
    expected = {
        XL320: {"model_number": (0, 2), "torque_enable": (24, 1), "led": (25, 1), "goal_position": (30, 2),
                "moving_speed": (32, 2), "torque_limit": (35, 2), "present_position": (37, 2),
                "present_speed": (39, 2), "present_load": (41, 2), "moving": (49, 1),
                "hardware_error_status": (50, 1), "operating_mode": (11, 1)},
        XL330_M077: {"model_number": (0, 2), "torque_enable": (64, 1), "led": (65, 1), "goal_position": (116, 4),
                     "profile_velocity": (112, 4), "present_position": (132, 4), "present_speed": (128, 4),
                     "present_load": (126, 2), "moving": (122, 1), "hardware_error_status": (70, 1),
                     "operating_mode": (11, 1)},
    }
    for table, regs in expected.items():
        for key, (address, size) in regs.items():
            assert (table[key].address, table[key].size) == (address, size), (table.model_name, key)
    assert XL320.model_number == 350 and XL330_M077.model_number == 1190
    assert set(MODELS) == {350, 1190} and model_name(350) == "XL-320" and "unknown" in model_name(7)


def test_access_and_areas():
    assert XL320["present_position"].access is Access.R
    assert XL320["goal_position"].access is Access.RW and XL320["goal_position"].area is Area.RAM
    assert XL320["min_position_limit"].area is Area.EEPROM and XL320.ram_start == 24
    assert XL330_M077.ram_start == 64
    assert XL330_M077["present_position"].signed
    assert XL330_M077["present_position"].decode(XL330_M077["present_position"].encode(-5)) == -5


def test_hardware_error_bits():
    assert XL320.decode_errors(0b101) == ["overload", "voltage"]
    assert fault_bit(XL320, "overload") == 1 and fault_bit(XL330_M077, "overload") == 32
    assert XL330_M077.decode_errors(0x40) == ["unknown-bits-0x40"]
    with pytest.raises(ValueError, match="encoder"):
        fault_bit(XL320, "encoder")
    with pytest.raises(KeyError, match="no register"):
        XL320["goal_velocity"]
