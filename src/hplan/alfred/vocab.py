"""ALFRED's object vocabulary and affordances (gen/constants.py), as the symbolic world needs them.

Source of every set: ../shared/docs/alfred-semantics.md §3 (ALFRED's constants, checked against the
shared data). The compatibility table is ALFRED's VAL_RECEPTACLE_OBJECTS, used as the symbolic model of
what THOR lets one place where.
"""

from __future__ import annotations

ACTIONS: tuple[str, ...] = (
    "OpenObject",
    "CloseObject",
    "PickupObject",
    "PutObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
    "SliceObject",
    "Stop",
)
INTERACTIONS: frozenset[str] = frozenset(ACTIONS[:-1])

TASK_TYPES: tuple[str, ...] = (
    "look_at_obj_in_light",
    "pick_and_place_simple",
    "pick_two_obj_and_place",
    "pick_and_place_with_movable_recep",
    "pick_clean_then_place_in_recep",
    "pick_cool_then_place_in_recep",
    "pick_heat_then_place_in_recep",
)

RECEPTACLES: frozenset[str] = frozenset(
    "ArmChair BathtubBasin Bed Bowl Box Cabinet Cart CoffeeMachine CoffeeTable CounterTop Cup Desk "
    "DiningTable Drawer Dresser Fridge GarbageCan HandTowelHolder LaundryHamper Microwave Mug Ottoman "
    "PaintingHanger Pan Plate Pot Safe Shelf SideTable SinkBasin Sofa StoveBurner TVStand Toaster Toilet "
    "ToiletPaperHanger TowelHolder".split()
)
MOVABLE_RECEPTACLES: frozenset[str] = frozenset("Bowl Box Cup Mug Plate Pan Pot".split())
OPENABLE: frozenset[str] = frozenset("Fridge Cabinet Microwave Drawer Safe Box Laptop".split())
# Boxes and laptops start open (the expert puts into boxes without opening them and closes laptops before
# picking them up); every other openable starts closed.
STARTS_OPEN: frozenset[str] = frozenset({"Box", "Laptop"})
TOGGLEABLE: frozenset[str] = frozenset(
    "DeskLamp FloorLamp Faucet Microwave CoffeeMachine Toaster StoveKnob LightSwitch Television Laptop "
    "Candle CellPhone ShowerHead".split()
)
SLICEABLE: frozenset[str] = frozenset("Apple Bread Egg Lettuce Potato Tomato".split())
KNIVES: frozenset[str] = frozenset({"Knife", "ButterKnife"})
# Number of pieces a slicing makes: slice ids run _0.._n-1 with n one more than the largest index the
# expert ever uses in the dataset (Apple 2, Tomato 6, Lettuce 7, Bread 8, Potato 8). Egg cracks into one.
SLICE_PIECES: dict[str, int] = {"Apple": 3, "Tomato": 7, "Lettuce": 8, "Bread": 9, "Potato": 9, "Egg": 1}


def sliced_type(obj_type: str) -> str:
    """The type of the pieces slicing makes (ALFRED has no Egg slice; THOR cracks the egg)."""
    return "EggCracked" if obj_type == "Egg" else obj_type + "Sliced"


_FOOD = "Apple AppleSliced Bread BreadSliced Lettuce LettuceSliced Potato PotatoSliced Tomato TomatoSliced"
_T = set(
    (
        "AlarmClock Apple AppleSliced BaseballBat BasketBall Book Bowl Box Bread BreadSliced ButterKnife CD "
        "Candle CellPhone Cloth CreditCard Cup DishSponge Egg Fork Glassbottle HandTowel Kettle KeyChain Knife "
        "Ladle Laptop Lettuce LettuceSliced Mug Newspaper Pan PaperTowel Pen Pencil PepperShaker Plate Pot "
        "Potato PotatoSliced RemoteControl SaltShaker SoapBar SoapBottle Spatula Spoon SprayBottle Statue "
        "TennisRacket TissueBox ToiletPaper ToiletPaperRoll Tomato TomatoSliced Vase Watch WateringCan "
        "WineBottle"
    ).split()
)


def _s(text: str) -> frozenset[str]:
    """A set of types from a space-separated list where 'X+S' means X and XSliced."""
    out: set[str] = set()
    for word in text.split():
        if word.endswith("+S"):
            out |= {word[:-2], word[:-2] + "Sliced"}
        else:
            out.add(word)
    return frozenset(out)


_MICROWAVE = _s("Apple+S Bowl Bread+S Cup Egg Glassbottle Mug Plate Potato+S Tomato+S")
_DRESSER = frozenset(
    _T
    - set(_FOOD.split())
    - set(
        "Egg BaseballBat ButterKnife DishSponge Fork HandTowel Kettle Knife Ladle Pan PaperTowel "
        "PepperShaker Pot SaltShaker SoapBar SoapBottle Spatula Spoon".split()
    )
)
_SOFA = _s("BasketBall Book Box CellPhone Cloth CreditCard KeyChain Laptop Newspaper Pillow RemoteControl")
_POT = _s("Apple+S ButterKnife DishSponge Egg Fork Knife Ladle Lettuce+S Potato+S Spatula Spoon Tomato+S")

VAL_RECEPTACLE_OBJECTS: dict[str, frozenset[str]] = {
    "CounterTop": frozenset(_T),
    "DiningTable": frozenset(_T),
    "CoffeeTable": frozenset(_T),
    "SideTable": frozenset(_T),
    "Shelf": frozenset(
        _T
        - set(_FOOD.split())
        - set("Egg BaseballBat BasketBall ButterKnife Fork Knife Ladle Laptop Pan Spatula Spoon TennisRacket".split())
    ),
    "Dresser": _DRESSER,
    "Desk": _DRESSER | {"SoapBottle"},
    "Plate": _s(
        "AlarmClock Apple+S Book ButterKnife CD Candle CellPhone Cloth CreditCard DishSponge Egg Fork "
        "Glassbottle KeyChain Knife Ladle Lettuce+S Mug PaperTowel Pen Pencil Potato+S Spatula Spoon "
        "TissueBox Tomato+S Watch"
    ),
    "Bowl": _s(
        "Apple+S ButterKnife CD Candle CellPhone Cloth CreditCard DishSponge Egg Fork KeyChain Knife Ladle "
        "Lettuce+S Mug PaperTowel Pen Pencil Potato+S RemoteControl Spatula Spoon Tomato+S Watch"
    ),
    "Pot": _POT,
    "Pan": _POT,
    "Mug": _s("ButterKnife Fork KeyChain Knife Pen Pencil Spoon Watch"),
    "Cup": _s("ButterKnife Fork Spoon"),
    "Box": _s(
        "AlarmClock Book CD Candle CellPhone Cloth CreditCard DishSponge Glassbottle KeyChain Mug "
        "PaperTowel Pen Pencil RemoteControl Statue TissueBox Vase Watch"
    ),
    "Microwave": _MICROWAVE,
    "Fridge": _MICROWAVE | _s("Lettuce+S Pan Pot WineBottle"),
    "SinkBasin": _s(
        "Apple+S Bowl ButterKnife Cloth Cup DishSponge Egg Fork Glassbottle HandTowel Kettle Knife Ladle "
        "Lettuce+S Mug Pan Plate Pot Potato+S SoapBar Spatula Spoon Tomato+S"
    ),
    "BathtubBasin": _s("Cloth DishSponge HandTowel SoapBar"),
    "Cabinet": _s(
        "Book Bowl Box CD Candle Cloth Cup DishSponge Glassbottle HandTowel Kettle Ladle Mug Newspaper Pan "
        "PepperShaker Plate Plunger Pot SaltShaker SoapBar SoapBottle SprayBottle TissueBox ToiletPaper "
        "ToiletPaperRoll Vase WateringCan WineBottle"
    ),
    "Drawer": _s(
        "Book ButterKnife CD Candle CellPhone Cloth CreditCard DishSponge Fork HandTowel KeyChain Knife "
        "Ladle Newspaper Pen Pencil PepperShaker RemoteControl SaltShaker SoapBar SoapBottle Spatula Spoon "
        "SprayBottle TissueBox ToiletPaper ToiletPaperRoll Watch WateringCan"
    ),
    "GarbageCan": _s(
        "Apple+S Bread+S CD Cloth DishSponge Egg HandTowel Lettuce+S Newspaper PaperTowel Pen Pencil "
        "Potato+S SoapBar SoapBottle SprayBottle TissueBox ToiletPaper ToiletPaperRoll Tomato+S WineBottle"
    ),
    "Sofa": _SOFA,
    "ArmChair": _SOFA,
    "Ottoman": _SOFA,
    "Bed": _s("BaseballBat BasketBall Book CellPhone Laptop Newspaper Pillow TennisRacket"),
    "Toilet": _s(
        "Candle Cloth DishSponge HandTowel Newspaper PaperTowel SoapBar SoapBottle SprayBottle TissueBox "
        "ToiletPaper ToiletPaperRoll"
    ),
    "Cart": _s(
        "Candle Cloth DishSponge HandTowel Mug PaperTowel Plunger SoapBar SoapBottle SprayBottle Statue "
        "TissueBox ToiletPaper ToiletPaperRoll Vase"
    ),
    "Safe": _s("CD CellPhone CreditCard KeyChain Statue Vase Watch"),
    "StoveBurner": _s("Kettle Pan Pot"),
    "CoffeeMachine": _s("Mug"),
    "Toaster": _s("BreadSliced"),
    "TVStand": _s("TissueBox"),
    "LaundryHamper": _s("Cloth"),
    "ToiletPaperHanger": _s("ToiletPaper ToiletPaperRoll"),
    "TowelHolder": _s("Towel"),
    "HandTowelHolder": _s("HandTowel"),
    "PaintingHanger": frozenset(),
}

# The expert's plans put a knife down after slicing in places the sampling table lacks (with forceAction,
# which THOR accepted): found by scanning every shared trajectory, these are the only such pairs.
for _recep in ("Cabinet", "Fridge", "GarbageCan", "Microwave", "Shelf"):
    VAL_RECEPTACLE_OBJECTS[_recep] = VAL_RECEPTACLE_OBJECTS[_recep] | KNIVES

PICKUPABLE: frozenset[str] = frozenset(set().union(*VAL_RECEPTACLE_OBJECTS.values()) | {"EggCracked"})

# Every type hplan accepts in a sub-goal or a scene: the types of the scene layouts (110, structural ones
# such as Faucet, Lamp and ShowerHead included), the pickupables and their slices, and the receptacles.
_LAYOUT_TYPES = (
    "AlarmClock Apple ArmChair BaseballBat BasketBall Bathtub BathtubBasin Bed Blinds Book Boots Bowl Box "
    "Bread ButterKnife CD Cabinet Candle Cart CellPhone Chair Cloth CoffeeMachine CoffeeTable CounterTop "
    "CreditCard Cup Curtains Desk DeskLamp DiningTable DishSponge Drawer Dresser Egg Faucet FloorLamp "
    "Footstool Fork Fridge GarbageCan Glassbottle HandTowel HandTowelHolder HousePlant Kettle KeyChain Knife "
    "Ladle Lamp Laptop LaundryHamper LaundryHamperLid Lettuce LightSwitch Microwave Mirror Mug Newspaper "
    "Ottoman Painting Pan PaperTowelRoll Pen Pencil PepperShaker Pillow Plate Plunger Poster Pot Potato "
    "RemoteControl Safe SaltShaker ScrubBrush Shelf ShowerCurtain ShowerDoor ShowerGlass ShowerHead SideTable "
    "Sink SinkBasin SoapBar SoapBottle Sofa Spatula Spoon SprayBottle Statue StoveBurner StoveKnob TVStand "
    "TeddyBear Television TennisRacket TissueBox Toaster Toilet ToiletPaper ToiletPaperHanger Tomato Towel "
    "TowelHolder Vase Watch WateringCan Window WineBottle"
)
OBJECT_TYPES: frozenset[str] = frozenset(_LAYOUT_TYPES.split()) | PICKUPABLE | RECEPTACLES


def accepts(receptacle_type: str, obj_type: str) -> bool:
    """Whether ALFRED's table lets `obj_type` be placed in `receptacle_type`."""
    return obj_type in VAL_RECEPTACLE_OBJECTS.get(receptacle_type, frozenset())


def type_of_id(object_id: str) -> str:
    """The type an ALFRED objectId names: the first field, or for 5-field child ids (Sink|…|SinkBasin,
    Apple|…|AppleSliced_3) the fifth with its `_n` suffix removed."""
    fields = object_id.split("|")
    if len(fields) >= 5:
        return fields[4].split("_")[0]
    return fields[0]


# the types an action needs its object to be (an action not listed takes any)
_NEEDS = {
    "OpenObject": OPENABLE,
    "CloseObject": OPENABLE,
    "ToggleObjectOn": TOGGLEABLE,
    "ToggleObjectOff": TOGGLEABLE,
    "PickupObject": PICKUPABLE,
    "PutObject": RECEPTACLES,
    "SliceObject": SLICEABLE,
}


def affords(action: str, obj_type: str) -> bool:
    """Whether an object of the type can take the action at all (a sink cannot be opened)."""
    return action not in _NEEDS or obj_type in _NEEDS[action]
