"""Difficulty variants of the lab tasks, for a benchmark where a policy's offline start is neither at the floor nor at
the ceiling (docs/lab_tasks.md#the-difficulty-variants; the starts measured: #the-calibrated-variants there).

At the paper's settings liquid transfer and the pipetting protocol sit at the floor (the actor's offline start from
20 demos is 0.00-0.02) and petri dish de-lidding at the ceiling (0.94): none of them can tell methods apart. A
variant is the same task, with the same stages, failure modes and expert, under its own ``default_difficulty`` and
its own name, so that every recipe, artefact folder and table keeps it apart from the paper's setting.
"""

from __future__ import annotations

import dataclasses

from .liquid_transfer import LiquidTransfer, LiquidTransferDifficulty
from .petri_dish import PetriDishDelidding, PetriDishDifficulty
from .pipetting_protocol import PipettingProtocol, PipettingProtocolDifficulty
from .tip_attachment import TipAttachmentDifficulty

WIDE_TUBE = LiquidTransferDifficulty(
    object_range=0.02,
    opening_radius=0.010,
    immersion_depth=0.0015,
    tube_volume=7500.0,
    dish_radius=0.045,
    dispense_height=0.05,
    target_fraction=0.7,
    spill_tolerance=8.0,
)


class LiquidTransferWideTube(LiquidTransfer):
    """Liquid transfer with a wider, fuller tube, a wider dispensing zone, a coarser volume, objects drawn from a
    smaller square and a longer time limit.

    The paper's tolerances ask for more precision near the tube than the actor's inputs give (docs/lab_tasks.md
    #headroom): its offline start hits the tube's wall, releases the plunger a few millimetres above the depth that
    draws liquid, draws part of the volume, spills drops from a plunger that creeps while it carries them, and runs
    out of its 120 steps while it hesitates above the tube. Here the opening is 10 mm instead of 7 (the tip passes
    up to 8.2 mm off the axis) and holds a 24 mm column instead of 19.5 (7500 uL), of which the tip must be 1.5 mm
    deep instead of 3 to draw; 70% of the 80 uL must reach the dish instead of 90%, and up to 8 uL may be spilled
    instead of none; the dish is 45 mm instead of 35 with a 5 cm dispensing height; the tube and dish are drawn in
    2 cm squares instead of 3; an episode has 160 steps. With the frozen wrist encoder its offline start is 0.30.

    Examples:
        >>> task = LiquidTransferWideTube()
        >>> task.name, task.stages, round(task.difficulty.align_tolerance, 4), task.max_episode_steps
        ('liquid_transfer_wide_tube', ('Insert', 'Aspirate', 'Lift', 'Spray'), 0.0082, 160)
    """

    name = "liquid_transfer_wide_tube"
    default_difficulty = WIDE_TUBE
    max_episode_steps = 160


class PetriDishDeliddingTightGrasp(PetriDishDelidding):
    """Petri dish de-lidding with a tighter grasp, a tighter placement and the dish drawn from a larger square.

    At the paper's 6 mm grasp tolerance the actor's pooled latents (2.5 mm median error near the lid) already place
    the gripper well enough: its offline start is 0.94. Here closing grasps the lid only within 2 mm of its centre,
    the released lid must rest within 6 mm of the mat's centre instead of 2 cm, and the dish is drawn in a 6 cm
    square instead of 3. With the frozen wrist encoder its offline start is 0.54 (a 2-3 mm grasp alone, or with
    the dish in 5 cm and a 1 cm placement: 0.64-0.72).

    Examples:
        >>> task = PetriDishDeliddingTightGrasp()
        >>> task.name, task.difficulty.grasp_tolerance, task.difficulty.place_tolerance, task.difficulty.object_range
        ('petri_dish_delidding_tight_grasp', 0.002, 0.006, 0.06)
    """

    name = "petri_dish_delidding_tight_grasp"
    default_difficulty = PetriDishDifficulty(object_range=0.06, grasp_tolerance=0.002, place_tolerance=0.006)


class PipettingProtocolWideTolerances(PipettingProtocol):
    """The pipetting protocol with a looser tip seat, liquid transfer's wide tube, stations drawn closer to their
    places, and 40 demos.

    At the paper's tolerances 40 of 50 offline-start episodes never seat the tip (misalignment 22, tip slip 18).
    Here the nozzle engages the tip up to 4 mm off its axis instead of 1.5 and a 2.5 mm press seats it instead of 4
    (the expert then descends onto the tip once within those 4 mm); the transfer is ``LiquidTransferWideTube``'s
    with the tip lifted 3 cm above the rim instead of 1 before it is carried, which keeps the expert's protocol
    above 150 steps (157-162 on seeds 0-7; with the wide tube alone 142-145); each station is drawn in a 1 cm square
    instead of 2. One actor learns its 9 stages from 40 demos instead of 20 (from 20 its offline start is 0.08).
    With the frozen wrist encoder its offline start is 0.42.

    Examples:
        >>> task = PipettingProtocolWideTolerances()
        >>> d = task.difficulty
        >>> task.name, d.tip.align_tolerance, d.tip.seat_depth, d.transfer.opening_radius, d.object_range, task.demos
        ('pipetting_protocol_wide_tolerances', 0.004, 0.0025, 0.01, 0.01, 40)
    """

    name = "pipetting_protocol_wide_tolerances"
    demos = 40
    default_difficulty = PipettingProtocolDifficulty(
        object_range=0.01,
        tip=TipAttachmentDifficulty(align_tolerance=0.004, seat_depth=0.0025),
        transfer=dataclasses.replace(WIDE_TUBE, lift_clearance=0.03),
    )
