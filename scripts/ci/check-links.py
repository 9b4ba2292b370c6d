#!/usr/bin/env python3
"""Checks every relative link in the repository's Markdown: the file exists, and an anchor
(`page.md#section`, or `#section` on the same page) names a heading or an `<a id>` there.
Headings become anchors as GitHub makes them. Exits 1, listing file:line for each broken link."""
import os
import re
import sys

SKIP_DIRS = {".git", "target", "runs", "node_modules", "__pycache__"}
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
HTML = re.compile(r"""<(?:a|img)\s[^>]*?(?:href|src)="([^"]+)\"""")


def slug(heading):
    """GitHub's anchor for a heading: markup dropped, lower case, punctuation out, spaces to -."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = re.sub(r"<[^>]+>", "", text)
    text = text.replace("`", "").replace("*", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path):
    """Every anchor a Markdown file defines, duplicates numbered as GitHub numbers them."""
    found, counts, fence = set(), {}, False
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.lstrip().startswith("```"):
                fence = not fence
                continue
            if fence:
                continue
            found.update(re.findall(r"""<a\s+(?:id|name)="([^"]+)\"""", line))
            m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
            if m:
                s = slug(m.group(1))
                n = counts.get(s, 0)
                counts[s] = n + 1
                found.add(s if n == 0 else f"{s}-{n}")
    return found


def prose(line, in_span):
    """The line's text outside code spans, which may run on from the line before, and
    whether a span is still open at its end."""
    parts = line.split("`")
    start = 1 if in_span else 0
    kept = "".join(parts[i] for i in range(start, len(parts), 2))
    return kept, (len(parts) - 1 + in_span) % 2 == 1


def links(path):
    """(line number, target) for each link outside code blocks and code spans."""
    fence, span = False, False
    with open(path, encoding="utf-8") as f:
        for no, line in enumerate(f, 1):
            if line.lstrip().startswith("```"):
                fence = not fence
                continue
            if fence:
                continue
            if not line.strip():
                span = False  # a code span ends with its paragraph
            line, span = prose(line, span)
            for m in LINK.finditer(line):
                yield no, m.group(1)
            for m in HTML.finditer(line):
                yield no, m.group(1)


def markdown_files(root):
    for d, dirs, files in os.walk(root):
        dirs[:] = [x for x in dirs if x not in SKIP_DIRS and not x.startswith(".venv")]
        for name in files:
            if name.endswith(".md"):
                yield os.path.join(d, name)


def broken(root):
    cache = {}
    for path in sorted(markdown_files(root)):
        for no, target in links(path):
            if re.match(r"^[a-z]+:", target):  # http:, https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
            where = f"{os.path.relpath(path, root)}:{no}"
            if not os.path.exists(dest):
                yield f"{where}: {target}: no such file"
            elif anchor and dest.endswith(".md"):
                if dest not in cache:
                    cache[dest] = anchors(dest)
                if anchor not in cache[dest]:
                    yield f"{where}: {target}: no anchor #{anchor} in {os.path.relpath(dest, root)}"


if __name__ == "__main__":
    root = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "..")
    bad = list(broken(os.path.abspath(root)))
    for b in bad:
        print(b)
    print(f"check-links: {len(bad)} broken link(s)", file=sys.stderr)
    sys.exit(1 if bad else 0)
