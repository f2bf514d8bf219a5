/** Previous/next paging for lists with a total count. */
export function Pager(props: { offset: number; limit: number; count: number; onOffset: (offset: number) => void }) {
  const { offset, limit, count } = props;
  if (count <= limit) return null;
  const last = Math.min(count, offset + limit);
  return (
    <nav class="pager" aria-label="Pages">
      <button type="button" disabled={offset === 0} onClick={() => props.onOffset(Math.max(0, offset - limit))}>
        ← Previous
      </button>
      <span>
        {offset + 1}–{last} of {count}
      </span>
      <button type="button" disabled={last >= count} onClick={() => props.onOffset(offset + limit)}>
        Next →
      </button>
    </nav>
  );
}
