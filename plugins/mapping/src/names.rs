//! Item-name normalisation and fuzzy lookup.
//!
//! Names come from captioners, detectors and people typing queries, so the same product shows up
//! as "Oat Milk", "oat  milk!", "OAT-MILK" or "oat milks". [`normalize`] maps all of those to one
//! key (`"oat milk"`), which is what the mapping clusters by; [`similarity`] and [`rank`] then
//! compare a query against the map's names tolerantly (typos, word order, extra words).

/// Words that end in `s` but are singular (or invariant): never singularised.
const INVARIANT: &[&str] = &[
    "asparagus",
    "bus",
    "chaos",
    "couscous",
    "glass",
    "grits",
    "hummus",
    "jeans",
    "lens",
    "mars",
    "molasses",
    "news",
    "pants",
    "scissors",
    "series",
    "species",
    "swiss",
];

/// Plurals that the suffix rules get wrong, with their singulars.
const IRREGULAR: &[(&str, &str)] = &[
    ("halves", "half"),
    ("kiwis", "kiwi"),
    ("knives", "knife"),
    ("leaves", "leaf"),
    ("loaves", "loaf"),
    ("shelves", "shelf"),
];

/// Singulars ending in `-ie` (their plurals end in `-ies` but do not become `-y`).
const IE_WORDS: &[&str] = &[
    "beanie",
    "boogie",
    "brownie",
    "calorie",
    "cookie",
    "foodie",
    "freebie",
    "genie",
    "hoodie",
    "lingerie",
    "movie",
    "nightie",
    "onesie",
    "pixie",
    "rookie",
    "rotisserie",
    "selfie",
    "smoothie",
    "sweetie",
    "veggie",
    "zombie",
];

/// Singulars ending in `-che` (their plurals end in `-ches` but keep the `e`).
const CHE_WORDS: &[&str] =
    &["ache", "brioche", "cache", "cliche", "headache", "moustache", "niche", "quiche"];

/// Normalises an item name into the key the map clusters and looks up by.
///
/// Steps, in order:
/// 1. Unicode-aware lowercase (`str::to_lowercase`).
/// 2. Letters and digits (any script, with combining accents) are kept, and so is `%`; a `.` or
///    `,` between two digits is kept as `.` (`"1,5L"` → `"1.5l"`); an apostrophe inside a word
///    is dropped (`"Kellogg's"` → `"kelloggs"`); every other character becomes a space.
/// 3. Whitespace is collapsed and trimmed.
/// 4. Each word is singularised with simple English rules: words of at most 3 letters, words
///    with a digit, words ending in `ss`, `us` or `is`, and a few invariant words (`news`,
///    `series`, `species`, `swiss`, `hummus`, ...) are unchanged; a few irregular plurals are
///    looked up (`knives` → `knife`); otherwise `-ies` → `-y` (`berries` → `berry`, but
///    `cookies` → `cookie` and `pies` → `pie`), `-oes` → `-o` (`tomatoes`), `-sses`, `-shes`,
///    `-ches`, `-xes`, `-zzes` drop `es` (`glasses` → `glass`, `boxes` → `box`), and any other
///    trailing `s` is dropped (`milks` → `milk`, `oats` → `oat`).
///
/// The result is idempotent: `normalize(&normalize(s)) == normalize(s)`.
pub fn normalize(name: &str) -> String {
    let lower: Vec<char> = name.to_lowercase().chars().collect();
    let mut cleaned = String::with_capacity(lower.len());
    for (k, &c) in lower.iter().enumerate() {
        let prev = k.checked_sub(1).and_then(|p| lower.get(p)).copied();
        let next = lower.get(k + 1).copied();
        let prev_digit = prev.is_some_and(char::is_numeric);
        let next_digit = next.is_some_and(char::is_numeric);
        if c.is_alphanumeric() || is_combining_mark(c) || c == '%' {
            cleaned.push(c);
        } else if (c == '.' || c == ',') && prev_digit && next_digit {
            cleaned.push('.');
        } else if is_apostrophe(c)
            && prev.is_some_and(char::is_alphanumeric)
            && next.is_some_and(char::is_alphanumeric)
        {
            // "kellogg's" → "kelloggs": the possessive stays one word.
        } else {
            cleaned.push(' ');
        }
    }
    cleaned.split_whitespace().map(singularize).collect::<Vec<_>>().join(" ")
}

/// Combining diacritical marks (U+0300–U+036F), e.g. the dot that `to_lowercase` leaves on `İ`.
fn is_combining_mark(c: char) -> bool {
    ('\u{0300}'..='\u{036F}').contains(&c)
}

fn is_apostrophe(c: char) -> bool {
    matches!(c, '\'' | '\u{2019}' | '\u{02BC}')
}

/// Singularises one lowercase word (see [`normalize`] for the rules).
fn singularize(word: &str) -> String {
    let letters = word.chars().count();
    if letters <= 3
        || !word.ends_with('s')
        || word.chars().any(char::is_numeric)
        || INVARIANT.contains(&word)
    {
        return word.to_owned();
    }
    if let Some((_, singular)) = IRREGULAR.iter().find(|(plural, _)| *plural == word) {
        return (*singular).to_owned();
    }
    if word.ends_with("ss") || word.ends_with("us") || word.ends_with("is") {
        return word.to_owned();
    }
    if let Some(stem) = word.strip_suffix("ies") {
        let ie = format!("{stem}ie");
        if letters <= 4 || IE_WORDS.contains(&ie.as_str()) {
            return ie;
        }
        return format!("{stem}y");
    }
    if let Some(stem) = word.strip_suffix("oes")
        && letters > 5
    {
        return format!("{stem}o");
    }
    if let Some(stem) = word.strip_suffix("ches") {
        let che = format!("{stem}che");
        if CHE_WORDS.contains(&che.as_str()) {
            return che;
        }
        return format!("{stem}ch");
    }
    for suffix in ["sses", "shes", "xes", "zzes"] {
        if word.ends_with(suffix) {
            return word[..word.len() - 2].to_owned();
        }
    }
    word[..word.len() - 1].to_owned()
}

/// How similar a query is to an item name, in [0, 1], on their [`normalize`]d forms.
///
/// * Equal normalised strings score 1.0; an empty one (either side) scores 0.0.
/// * **Token score** (soft Dice over the two sets of distinct words `Q` and `N`):
///   `2 · M / (|Q| + |N|)`, where `M` is the total of a one-to-one matching of query words to
///   name words (greedy, best pairs first). A pair of words scores `1 − d / max(len)` where `d`
///   is their optimal-string-alignment edit distance (Levenshtein plus adjacent transpositions),
///   if `d` is within the tolerance of the shorter word — 0 edits up to 3 letters, 1 edit for
///   4–7 letters, 2 edits from 8 letters — and 0 otherwise; words with a digit (`1l`, `1.5l`,
///   `2%`) must match exactly.
/// * **Compact score**, for names that differ in spacing (`"oatmilk"` vs `"oat milk"`): with the
///   spaces removed, `c = 1 − d / max(len)`; it counts as `0.95 · c` when `c ≥ 0.8` and both
///   strings hold the same digits in the same order, else 0.
/// * The result is the larger of the two.
///
/// So `"oat mlik"` vs `"oat milk"` scores 0.875, `"oat milk"` vs `"oat milk 1l"` 0.8,
/// `"oat milk"` vs `"almond milk"` 0.5, and unrelated names 0.
pub fn similarity(query: &str, name: &str) -> f64 {
    similarity_normalized(&normalize(query), &normalize(name))
}

/// [`similarity`] of two already normalised strings.
fn similarity_normalized(query: &str, name: &str) -> f64 {
    if query.is_empty() || name.is_empty() {
        return 0.0;
    }
    if query == name {
        return 1.0;
    }
    token_score(query, name).max(compact_score(query, name))
}

fn distinct_words(s: &str) -> Vec<Vec<char>> {
    let mut words: Vec<Vec<char>> = Vec::new();
    for w in s.split_whitespace() {
        let chars: Vec<char> = w.chars().collect();
        if !words.contains(&chars) {
            words.push(chars);
        }
    }
    words
}

fn token_score(query: &str, name: &str) -> f64 {
    let (matched, q, n) = token_match(query, name);
    if q == 0 || n == 0 {
        return 0.0;
    }
    2.0 * matched / (q + n) as f64
}

/// The total `M` of the one-to-one matching of the query's distinct words to the name's (see
/// [`similarity`]), and the two word counts.
fn token_match(query: &str, name: &str) -> (f64, usize, usize) {
    let q = distinct_words(query);
    let n = distinct_words(name);
    if q.is_empty() || n.is_empty() {
        return (0.0, q.len(), n.len());
    }
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, a) in q.iter().enumerate() {
        for (j, b) in n.iter().enumerate() {
            let s = word_similarity(a, b);
            if s > 0.0 {
                pairs.push((s, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut q_used = vec![false; q.len()];
    let mut n_used = vec![false; n.len()];
    let mut matched = 0.0;
    for (s, i, j) in pairs {
        if !q_used[i] && !n_used[j] {
            q_used[i] = true;
            n_used[j] = true;
            matched += s;
        }
    }
    (matched, q.len(), n.len())
}

/// How well an item name answers a person's query, in [0, 1] (`piggyback query`, the fleet's
/// `…/map?item=NAME`). Unlike [`similarity`], which compares two names of one product and so is
/// symmetric, a query is usually a part of the name a store stocks it under: "ketchup" asks for
/// "kestrel ketchup 500ml". So the score is mostly the query's **coverage** — the share of its
/// distinct words found in the name (`M / |Q|`, the same word matching and typo tolerance as
/// [`similarity`]) — and a quarter the two-sided token score, so that of two names holding
/// every query word the one with fewer other words ranks first:
/// `0.75 · M / |Q| + 0.25 · 2M / (|Q| + |N|)`. Spacing is forgiven: the query with its spaces
/// removed is also scored as one word against each word of the name and each pair of adjacent
/// words joined ("sun screen" finds "sunscreen"), and by the compact score of [`similarity`]
/// ("oatmilk"); the largest counts. Equal names score 1.
///
/// So `"ketchup"` vs `"kestrel ketchup 500ml"` scores 0.875, `"milk"` vs `"oat milk"` 0.92,
/// `"ketchpu"` (a typo) 0.75, and `"oat milk"` vs `"almond milk"` 0.5 (half the query missing).
pub fn query_score(query: &str, name: &str) -> f64 {
    query_score_normalized(&normalize(query), &normalize(name))
}

fn query_score_normalized(query: &str, name: &str) -> f64 {
    if query.is_empty() || name.is_empty() {
        return 0.0;
    }
    if query == name {
        return 1.0;
    }
    let (m, q, n) = token_match(query, name);
    let token =
        if q == 0 || n == 0 { 0.0 } else { 0.75 * m / q as f64 + 0.25 * 2.0 * m / (q + n) as f64 };
    // spacing within the name's words: "sun screen" for "sunscreen", "sunscreen" for "sun
    // screen" (the query, spaces removed, against each word and each pair of adjacent words)
    let joined: Vec<char> = query.chars().filter(|c| !c.is_whitespace()).collect();
    let words: Vec<Vec<char>> = name.split_whitespace().map(|w| w.chars().collect()).collect();
    let pairs = words.windows(2).map(|w| [w[0].as_slice(), w[1].as_slice()].concat());
    let spaced = words
        .iter()
        .cloned()
        .chain(pairs)
        .map(|w| word_similarity(&joined, &w))
        .fold(0.0, f64::max);
    let spaced = 0.75 * spaced + 0.25 * 2.0 * spaced / (1 + words.len()) as f64;
    token.max(spaced).max(compact_score(query, name))
}

fn word_similarity(a: &[char], b: &[char]) -> f64 {
    if a == b {
        return 1.0;
    }
    if a.iter().chain(b).copied().any(char::is_numeric) {
        return 0.0;
    }
    let allowed = match a.len().min(b.len()) {
        0..=3 => 0,
        4..=7 => 1,
        _ => 2,
    };
    if a.len().abs_diff(b.len()) > allowed {
        return 0.0;
    }
    let d = edit_distance(a, b);
    if d <= allowed { 1.0 - d as f64 / a.len().max(b.len()) as f64 } else { 0.0 }
}

fn compact_score(query: &str, name: &str) -> f64 {
    let q: Vec<char> = query.chars().filter(|c| !c.is_whitespace()).collect();
    let n: Vec<char> = name.chars().filter(|c| !c.is_whitespace()).collect();
    let digits = |s: &[char]| s.iter().copied().filter(|c| c.is_numeric()).collect::<Vec<_>>();
    let longest = q.len().max(n.len());
    if longest == 0 || digits(&q) != digits(&n) {
        return 0.0;
    }
    let c = 1.0 - edit_distance(&q, &n) as f64 / longest as f64;
    if c >= 0.8 { 0.95 * c } else { 0.0 }
}

/// Optimal string alignment distance: insertions, deletions, substitutions and transpositions of
/// adjacent characters, each costing 1 (no substring edited twice).
fn edit_distance(a: &[char], b: &[char]) -> usize {
    let w = b.len() + 1;
    // Three rolling rows: i − 2, i − 1, i.
    let mut prev2 = vec![0usize; w];
    let mut prev: Vec<usize> = (0..w).collect();
    let mut cur = vec![0usize; w];
    for i in 1..=a.len() {
        cur[0] = i;
        for j in 1..w {
            let cost = usize::from(a[i - 1] != b[j - 1]);
            let mut d = (prev[j] + 1).min(cur[j - 1] + 1).min(prev[j - 1] + cost);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                d = d.min(prev2[j - 2] + 1);
            }
            cur[j] = d;
        }
        std::mem::swap(&mut prev2, &mut prev);
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// Ranks `items` by the [`query_score`] of their names for `query`, best first.
///
/// Items scoring below `min_score` are left out (pass a `min_score` above 0 to drop unrelated
/// names). Equal scores are ordered by name (byte order of `name_of`), then by their order in
/// `items`, so the ranking is deterministic.
pub fn rank<'a, T>(
    query: &str,
    items: &'a [T],
    name_of: impl Fn(&T) -> &str,
    min_score: f64,
) -> Vec<(f64, &'a T)> {
    let q = normalize(query);
    let mut scored: Vec<(f64, &'a T)> = items
        .iter()
        .filter_map(|item| {
            let s = query_score_normalized(&q, &normalize(name_of(item)));
            (s >= min_score).then_some((s, item))
        })
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then_with(|| name_of(a.1).cmp(name_of(b.1))));
    scored
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_of_one_name_normalise_alike() {
        let key = normalize("Oat Milk");
        assert_eq!(key, "oat milk");
        for s in ["oat  milk!", "OAT-MILK", "oat milks", "  Oat\tMilk  ", "oat_milk", "Oat Milks."]
        {
            assert_eq!(normalize(s), key, "{s:?}");
        }
    }

    #[test]
    fn singular_rules() {
        let cases = [
            ("Cookies", "cookie"),
            ("Swiss Cheese", "swiss cheese"),
            ("milks", "milk"),
            ("boxes", "box"),
            ("berries", "berry"),
            ("glasses", "glass"),
            ("glass", "glass"),
            ("bus", "bus"),
            ("hummus", "hummus"),
            ("couscous", "couscous"),
            ("asparagus", "asparagus"),
            ("news", "news"),
            ("series", "series"),
            ("species", "species"),
            ("tennis", "tennis"),
            ("peas", "pea"),
            ("gas", "gas"),
            ("oats", "oat"),
            ("pies", "pie"),
            ("tomatoes", "tomato"),
            ("shoes", "shoe"),
            ("peaches", "peach"),
            ("brioches", "brioche"),
            ("dishes", "dish"),
            ("knives", "knife"),
            ("olives", "olive"),
            ("apples", "apple"),
            ("Kellogg's Corn Flakes", "kellogg corn flake"),
        ];
        for (input, want) in cases {
            assert_eq!(normalize(input), want, "{input:?}");
        }
    }

    #[test]
    fn numbers_units_and_unicode() {
        assert_eq!(normalize("Oat Milk 1.5L"), "oat milk 1.5l");
        assert_eq!(normalize("Oat Milk 1,5 L"), "oat milk 1.5 l");
        assert_eq!(normalize("Milk 2%"), "milk 2%");
        assert_eq!(normalize("end. 12"), "end 12");
        assert_eq!(normalize("CRÈME FRAÎCHE"), "crème fraîche");
        assert_eq!(normalize("Größe"), "größe");
        assert_eq!(normalize("МОЛОКО"), "молоко");
        assert_eq!(normalize("  !!  "), "");
        assert_eq!(normalize(""), "");
    }

    #[test]
    fn normalize_is_idempotent() {
        for s in [
            "Oat Milks",
            "Cookies & Cream",
            "glasses",
            "tomatoes",
            "Kellogg's",
            "1.5L boxes",
            "İstanbul çays",
            "berries",
            "knives",
            "brioches",
        ] {
            let once = normalize(s);
            assert_eq!(normalize(&once), once, "{s:?}");
        }
    }

    #[test]
    fn similarity_examples() {
        assert_eq!(similarity("Oat Milk", "oat milks"), 1.0);
        let typo = similarity("oat mlik", "oat milk");
        assert!(typo >= 0.7, "typo scored {typo}");
        let almond = similarity("oat milk", "almond milk");
        let sized = similarity("oat milk", "oat milk 1l");
        assert!(almond < sized, "almond {almond} vs sized {sized}");
        assert!((sized - 0.8).abs() < 1e-12);
        assert!((almond - 0.5).abs() < 1e-12);
        assert!(similarity("oat milk", "dish soap") < 1e-12);
        assert!(similarity("oatmilk", "oat milk") > 0.9);
        assert!(similarity("milk 1l", "milk 2l") <= 0.5);
        assert_eq!(similarity("", "oat milk"), 0.0);
        assert!((similarity("milk oat", "oat milk") - 1.0).abs() < 1e-12);
    }

    #[test]
    fn similarity_is_bounded() {
        let names = ["oat milk", "oat mlik", "almond milk", "a", "milk milk", "xyz 1l", ""];
        for a in names {
            for b in names {
                let s = similarity(a, b);
                assert!((0.0..=1.0).contains(&s), "{a:?} {b:?} {s}");
            }
        }
    }

    #[test]
    fn edit_distance_counts_transpositions() {
        let c = |s: &str| s.chars().collect::<Vec<_>>();
        assert_eq!(edit_distance(&c("milk"), &c("mlik")), 1);
        assert_eq!(edit_distance(&c("kitten"), &c("sitting")), 3);
        assert_eq!(edit_distance(&c(""), &c("abc")), 3);
        assert_eq!(edit_distance(&c("abc"), &c("abc")), 0);
    }

    #[test]
    fn a_query_finds_a_product_by_one_word_of_its_name() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(close(query_score("ketchup", "Kestrel Ketchup 500ml"), 0.875));
        assert!(close(query_score("milk", "Oat Milk"), 0.75 + 0.25 * 2.0 / 3.0));
        assert!(close(query_score("oat milk", "almond milk"), 0.5));
        assert!(close(query_score("Oat Milk", "oat milks"), 1.0));
        // a typo, a plural, spacing
        assert!(query_score("ketchpu", "kestrel ketchup 500ml") > 0.7);
        assert!(query_score("granolas", "meadow granola 750g") > 0.85);
        assert!(query_score("sun screen", "harbor sunscreen spf50") >= 0.6);
        // another product sharing no word, or only a brand the query does not name
        assert_eq!(query_score("ketchup", "kestrel mustard 500ml"), 0.0);
        // every query word in the name: the shorter name first
        assert!(
            query_score("oat milk", "oat milk 1l") > query_score("oat milk", "meadow oat milk 1l")
        );
        // the name association stays two-sided: a word is not the same product
        assert!(similarity("ketchup", "kestrel ketchup 500ml") < 0.6);
    }

    #[test]
    fn rank_orders_best_first_with_name_ties() {
        let items = ["almond milk", "oat milk 1l", "Oat Milk", "dish soap", "oat milk 2l"];
        let ranked = rank("oat mlik", &items, |s| s, 0.3);
        let names: Vec<&str> = ranked.iter().map(|(_, s)| **s).collect();
        assert_eq!(names, ["Oat Milk", "oat milk 1l", "oat milk 2l", "almond milk"]);
        assert!(ranked.windows(2).all(|w| w[0].0 >= w[1].0));
        let none = rank("oat milk", &items, |s| s, 1.1);
        assert!(none.is_empty());
    }
}
