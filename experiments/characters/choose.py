"""Chooses the wide training set and the held-out set of characters, once, deterministically.

    python experiments/characters/choose.py [--check]

Writes `wide.txt` (120 characters) and `heldout.txt` (20) to the package's
`calligrax/characters/` (read with `calligrax.resources.character_list`), one line each,
and prints their counts by script and stroke count; `--check` writes nothing and fails if the
files differ from what it would write. docs/decisions.md#character-lists says why.

The pool: the 46 basic hiragana and 46 basic katakana (no small kana, no voicing marks) and
the kyōiku kanji of grades 1 to 3 (the 440 taught first, the most common) and 永, of 1 to 12
strokes, stroke counts from KanjiVG (its `<path>`s). Every one must load with `glyphs.load_glyph`.

1. 花 is held out first: it is the README's example of a character the wide policy never saw.
2. The wide set: 20 hiragana, 20 katakana and 80 kanji. It holds the five default characters
   一人あ永書 (so the wide policy can be compared with the default one on them). Then, rarest
   first, every KanjiVG stroke type (`kvg:type` without its variant letter, e.g. ㇕ of ㇕b)
   that the remaining pool has and the set lacks brings in one kanji with it, drawn at random.
   The rest is drawn at random within stroke counts, as even over the counts as the pool
   allows (only 一 has 1 stroke).
3. The held-out set, from what is left: 2 hiragana, 2 katakana and 16 kanji (花 among them),
   drawn the same way: its kanji span 2 to 12 strokes, its kana 1 to 4.

The draws use `random.Random(SEED)` over the pool in a fixed order, so the lists depend only
on this file and on KanjiVG's stroke counts.
"""

from __future__ import annotations

import argparse
import collections
import random
import sys
from pathlib import Path

from calligrax import resources
from calligrax.task import glyphs

SEED = 19
LISTS = Path(__file__).resolve().parents[2] / "calligrax" / "characters"
WIDE_FILE = LISTS / "wide.txt"
HELDOUT_FILE = LISTS / "heldout.txt"

HIRAGANA = (
    "あいうえおかきくけこさしすせそたちつてとなにぬねのはひふへほまみむめもやゆよらりるれろわをん"
)
KATAKANA = (
    "アイウエオカキクケコサシスセソタチツテトナニヌネノハヒフヘホマミムメモヤユヨラリルレロワヲン"
)
# The kyōiku kanji of grades 1, 2 and 3 (80, 160 and 200; the 2020 list), by reading.
GRADE_1 = (
    "一右雨円王音下火花貝学気九休玉金空月犬見五口校左三山子四糸字耳七車手十出女小上森人水正生"
    "青夕石赤千川先早草足村大男竹中虫町天田土二日入年白八百文木本名目立力林六"
)
GRADE_2 = (
    "引羽雲園遠何科夏家歌画回会海絵外角楽活間丸岩顔汽記帰弓牛魚京強教近兄形計元言原戸古午後語"
    "工公広交光考行高黄合谷国黒今才細作算止市矢姉思紙寺自時室社弱首秋週春書少場色食心新親図数"
    "西声星晴切雪船線前組走多太体台地池知茶昼長鳥朝直通弟店点電刀冬当東答頭同道読内南肉馬売買"
    "麦半番父風分聞米歩母方北毎妹万明鳴毛門夜野友用曜来里理話"
)
GRADE_3 = (
    "悪安暗医委意育員院飲運泳駅央横屋温化荷界開階寒感漢館岸起期客究急級宮球去橋業曲局銀区苦具"
    "君係軽血決研県庫湖向幸港号根祭皿仕死使始指歯詩次事持式実写者主守取酒受州拾終習集住重宿所"
    "暑助昭消商章勝乗植申身神真深進世整昔全相送想息速族他打対待代第題炭短談着注柱丁帳調追定庭"
    "笛鉄転都度投豆島湯登等動童農波配倍箱畑発反坂板皮悲美鼻筆氷表秒病品負部服福物平返勉放味命"
    "面問役薬由油有遊予羊洋葉陽様落流旅両緑礼列練路和"
)
MAX_STROKES = 12
DEFAULTS = resources.DEFAULT_CHARACTERS
SHOWCASE = "花"
WIDE_SIZES = {"hiragana": 20, "katakana": 20, "kanji": 80}
HELDOUT_SIZES = {"hiragana": 2, "katakana": 2, "kanji": 16}


def strokes_of(char: str) -> int:
    return glyphs.load_glyph(char).num_strokes


def stroke_types(char: str) -> set[str]:
    """The glyph's KanjiVG stroke types without variants: '㇕b' and '㇕b/㇆' -> '㇕'."""
    return {s.kvg_type[0] for s in glyphs.load_glyph(char).strokes if s.kvg_type}


def pools() -> dict[str, list[str]]:
    """Script -> the pool's characters in their fixed order."""
    grades = GRADE_1 + GRADE_2 + GRADE_3 + "永"  # 永, a default character, is of grade 5
    kanji = [c for c in grades if strokes_of(c) <= MAX_STROKES]
    return {"hiragana": list(HIRAGANA), "katakana": list(KATAKANA), "kanji": kanji}


def quotas(n: int, by_count: dict[int, list[str]], rng: random.Random) -> dict[int, int]:
    """How many to draw per stroke count: as even as the counts' sizes allow, n in all
    (water filling; the counts that get one more are drawn at random)."""
    quota = dict.fromkeys(by_count, 0)
    left = n
    while left:
        open_ = [k for k in sorted(by_count) if quota[k] < len(by_count[k])]
        if not open_:
            raise SystemExit(f"the pool has fewer than {n} characters")
        if left >= len(open_):
            for k in open_:
                quota[k] += 1
            left -= len(open_)
        else:
            for k in rng.sample(open_, left):
                quota[k] += 1
            left = 0
    return quota


def draw(pool: list[str], n: int, must: str, rng: random.Random, cover_types: bool) -> list[str]:
    """n characters of `pool`: `must`, then (with `cover_types`) one per missing stroke type,
    then the rest at random, even over the stroke counts."""
    by_count: dict[int, list[str]] = collections.defaultdict(list)
    for c in pool:
        by_count[strokes_of(c)].append(c)
    quota = quotas(n, by_count, rng)
    chosen = [c for c in pool if c in must]
    if cover_types:
        have = set().union(*(stroke_types(c) for c in chosen))
        frequency = collections.Counter(t for c in pool for t in stroke_types(c))
        for kind in sorted(frequency, key=lambda t: (frequency[t], t)):
            if kind in have:
                continue
            options = [c for c in pool if kind in stroke_types(c) and c not in chosen]
            fits = [c for c in options if sum(strokes_of(x) == strokes_of(c) for x in chosen)
                    < quota[strokes_of(c)]]  # fmt: skip
            pick = rng.choice(fits or options)
            chosen.append(pick)
            have |= stroke_types(pick)
    for k in sorted(by_count):
        taken = sum(strokes_of(c) == k for c in chosen)
        rest = [c for c in by_count[k] if c not in chosen]
        chosen += rng.sample(rest, max(0, quota[k] - taken))
    if len(chosen) != n:
        raise SystemExit(f"drew {len(chosen)} characters, not {n}: adjust the sizes")
    return sorted(chosen, key=lambda c: (strokes_of(c), pool.index(c)))


def choose() -> tuple[str, str]:
    """(the wide set, the held-out set), each script in turn, by stroke count."""
    rng = random.Random(SEED)
    wide, heldout = [], []
    for script, pool in pools().items():
        rest = [c for c in pool if c != SHOWCASE]
        chosen = draw(rest, WIDE_SIZES[script], DEFAULTS, rng, cover_types=script == "kanji")
        wide += chosen
        rest = [c for c in pool if c not in chosen]
        heldout += draw(rest, HELDOUT_SIZES[script], SHOWCASE, rng, cover_types=False)
    return "".join(wide), "".join(heldout)


def statistics(chars: str) -> str:
    """One line per script: its count and its counts by stroke count."""
    lines = []
    for script, pool in pools().items():
        mine = [c for c in chars if c in pool]
        counts = collections.Counter(strokes_of(c) for c in mine)
        spread = ", ".join(f"{k}: {counts[k]}" for k in sorted(counts))
        lines.append(f"  {script} {len(mine)} (by strokes {spread})")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--check", action="store_true", help="compare with the files only")
    args = parser.parse_args()
    wide, heldout = choose()
    assert not set(wide) & set(heldout) and set(DEFAULTS) <= set(wide)
    for path, chars in ((WIDE_FILE, wide), (HELDOUT_FILE, heldout)):
        if args.check:
            if not path.is_file() or path.read_text(encoding="utf-8") != chars + "\n":
                print(f"{path} differs from what choose.py draws", file=sys.stderr)
                return 1
        else:
            path.write_text(chars + "\n", encoding="utf-8")
        print(f"{path.name}: {len(chars)} characters\n{statistics(chars)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
